//! Progress of long work (`eval`, `collect`, `perception eval`, `sim render`…): a bar on a
//! terminal, and where standard error is not one (logs, CI, docker) a plain line every few
//! seconds, so that nothing runs for minutes in silence.

use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// How often the plain line is printed when standard error is not a terminal.
pub const LINE_EVERY: Duration = Duration::from_secs(5);

/// A counter of `len` units of work, shown as it goes.
pub struct Progress {
    what: String,
    len: u64,
    bar: Option<ProgressBar>,
    /// (when the last line was printed, when the work began) for the plain lines.
    lines: Option<Mutex<(Instant, Instant)>>,
}

impl Progress {
    /// A bar on a terminal, else a line every [`LINE_EVERY`].
    pub fn new(len: u64, what: &str) -> Progress {
        let tty = std::io::stderr().is_terminal();
        Progress::with(len, what, tty, true)
    }

    /// Shows nothing (a caller that prints its own lines).
    pub fn hidden() -> Progress {
        Progress::with(0, "", false, false)
    }

    fn with(len: u64, what: &str, tty: bool, shown: bool) -> Progress {
        let bar = (shown && tty).then(|| {
            let bar = ProgressBar::new(len);
            bar.set_style(
                ProgressStyle::with_template(
                    "{msg:>10} [{bar:40}] {pos}/{len} ({rate}, {eta} left)",
                )
                .map(|s| s.with_key("rate", rate))
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            bar.set_message(what.to_string());
            bar
        });
        let now = Instant::now();
        Progress {
            what: what.to_string(),
            len,
            bar,
            lines: (shown && !tty).then(|| Mutex::new((now, now))),
        }
    }

    /// `done` units are done.
    pub fn set(&self, done: u64) {
        if let Some(bar) = &self.bar {
            bar.set_position(done);
        }
        if let Some(lines) = &self.lines
            && let Ok(mut t) = lines.lock()
            && (t.0.elapsed() >= LINE_EVERY || done == self.len)
        {
            t.0 = Instant::now();
            eprintln!("{}", line(&self.what, done, self.len, t.1.elapsed()));
        }
    }

    /// Removes the bar (the plain lines stay as printed).
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// The bar's rate, in whole units per second (indicatif's own `{per_sec}` prints
/// `667.8021/s`).
fn rate(state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write) {
    let _ = write!(w, "{}", rate_text(state.per_sec()));
}

fn rate_text(per_sec: f64) -> String {
    if per_sec >= 10.0 || per_sec == 0.0 {
        format!("{per_sec:.0}/s")
    } else {
        format!("{per_sec:.1}/s")
    }
}

/// `eval: 40/100 (40 %), 61 s, about 92 s left`.
pub fn line(what: &str, done: u64, len: u64, elapsed: Duration) -> String {
    let secs = elapsed.as_secs_f64();
    let percent = 100.0 * done as f64 / len.max(1) as f64;
    let left = if done > 0 && done < len {
        format!(
            ", about {:.0} s left",
            secs * (len - done) as f64 / done as f64
        )
    } else {
        String::new()
    };
    format!("{what}: {done}/{len} ({percent:.0} %), {secs:.0} s{left}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bar_shows_a_rate_in_whole_units() {
        assert_eq!(rate_text(667.8021), "668/s");
        assert_eq!(rate_text(2.345), "2.3/s");
        assert_eq!(rate_text(0.0), "0/s");
    }

    #[test]
    fn the_plain_line_says_how_far_and_how_long() {
        assert_eq!(
            line("eval", 40, 100, Duration::from_secs(60)),
            "eval: 40/100 (40 %), 60 s, about 90 s left"
        );
        assert_eq!(
            line("eval", 100, 100, Duration::from_secs(150)),
            "eval: 100/100 (100 %), 150 s"
        );
        assert_eq!(
            line("collect", 0, 0, Duration::ZERO),
            "collect: 0/0 (0 %), 0 s"
        );
    }
}
