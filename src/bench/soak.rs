//! `latentdrive bench soak --actors 64 --seconds 600`: a long run of N light actor sessions (as
//! `bench scale`: synthetic transitions, each its own zenoh session and sequence numbers, heeding
//! the replay service's flow signal) against one replay service and one learner (child
//! processes). Every second it samples both roles' resident memory (from /proc) and statuses;
//! at the end it fits each role's memory growth after the warm-up (MB per minute), checks the
//! ingest and sample rates in 10-second windows against their median, and reports the largest
//! queue each role held. `--check` makes a failed verdict the exit status.

use crate::bench::scale::{Pacer, Stack, usage};
use crate::cli::SoakBenchArgs;
use anyhow::{Context, Result};
use latentdrive_common::config::Config;
use serde::Serialize;
use std::io::Write;
use std::time::{Duration, Instant};

/// One second of the soak.
#[derive(Clone, Debug, Serialize)]
pub struct SoakSample {
    pub t_s: f64,
    pub replay_rss_mb: f64,
    pub learner_rss_mb: f64,
    /// Transitions accepted by the replay service since the start.
    pub accepted: u64,
    /// Transitions sampled by the learner since the start (items of every batch).
    pub sampled: u64,
    pub updates: u64,
    /// Batches the replay service holds back for the rate limiter, and queries waiting.
    pub pending_batches: usize,
    pub waiting_queries: usize,
    pub gaps: u64,
    pub rejected: u64,
}

/// What the soak prints.
#[derive(Clone, Debug, Serialize)]
pub struct SoakReport {
    pub actors: usize,
    pub offered_per_actor: f64,
    /// The rate limiter's ratio the run held.
    pub samples_per_insert: f64,
    pub warmup_s: f64,
    pub measured_s: f64,
    pub replay_rss_mb_start: f64,
    pub replay_rss_mb_end: f64,
    /// Least-squares slope of resident memory over the measured seconds.
    pub replay_rss_mb_per_min: f64,
    pub learner_rss_mb_start: f64,
    pub learner_rss_mb_end: f64,
    pub learner_rss_mb_per_min: f64,
    pub ingest_per_sec_median: f64,
    /// The slowest 10-second window's rate over the median window's.
    pub ingest_slowest_window: f64,
    pub samples_per_sec_median: f64,
    pub samples_slowest_window: f64,
    pub updates_per_sec: f64,
    pub max_pending_batches: usize,
    pub max_waiting_queries: usize,
    /// Messages missing at the replay service (by sequence number), and refused, over the run.
    pub gaps: u64,
    pub rejected: u64,
    /// Synthetic actors: transitions they published over the whole run, warm-up included,
    /// and of those the replay service accepted, inserted or held back for the rate limiter
    /// (read once the last had time to arrive).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sent_transitions: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accepted_transitions: Option<u64>,
    /// What failed the verdict (empty: passed).
    pub failures: Vec<String>,
}

/// Memory may grow by at most this share of its size at the start of the measurement, or
/// this many MB if more, over the measured time (the slope times the time).
const GROWTH_SHARE: f64 = 0.05;
const GROWTH_MB: f64 = 8.0;
/// Every 10-second window's rate is at least this share of the median window's.
const STEADY_SHARE: f64 = 0.5;
const WINDOW_S: usize = 10;

/// Runs the soak.
pub fn run(base: &Config, args: SoakBenchArgs) -> Result<()> {
    if args.processes {
        return crate::bench::soak_processes::run(base, args);
    }
    anyhow::ensure!(
        (1..=1024).contains(&args.actors),
        "--actors must be 1 to 1024"
    );
    anyhow::ensure!(
        args.seconds >= 2.0 * WINDOW_S as f64,
        "--seconds must be at least {}",
        2 * WINDOW_S
    );
    let mut csv = match &args.csv {
        Some(path) => Some(Csv::create(path)?),
        None => None,
    };
    let mut stack = Stack::start(base, "soak", args.samples_per_insert, args.actors)?;
    stack.wait_for_statuses()?;
    let (samples, sent) = drive(&mut stack, &args, csv.as_mut())?;
    let accepted = settle(&stack, sent)?;
    let samples_per_insert = stack.cfg.replay.samples_per_insert;
    let batch = stack.cfg.actor.publish_batch;
    drop(stack);
    let mut report = report(&args, &samples, samples_per_insert, batch)?;
    (report.sent_transitions, report.accepted_transitions) = (Some(sent), Some(accepted));
    if accepted != sent {
        report.failures.push(format!(
            "{sent} transitions sent, {accepted} accepted by the replay service"
        ));
    }
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?)?;
    }
    if args.check && !report.failures.is_empty() {
        anyhow::bail!("soak failed: {}", report.failures.join("; "));
    }
    Ok(())
}

/// How long the replay service has to accept what was sent last.
const SETTLE: Duration = Duration::from_secs(10);

/// Waits (at most [`SETTLE`]) until the replay service has accepted `sent` transitions
/// (received and taken, whether inserted or still held back for the rate limiter); returns
/// what it accepted.
fn settle(stack: &Stack, sent: u64) -> Result<u64> {
    let deadline = Instant::now() + SETTLE;
    loop {
        let r = stack.watch.replay().context("no replay status")?;
        let accepted: u64 = r.actors.values().map(|a| a.transitions).sum();
        if accepted >= sent || Instant::now() >= deadline {
            return Ok(accepted);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Publishes at the offered rate and samples once a second until the end; returns the
/// samples and the transitions published.
fn drive(
    stack: &mut Stack,
    args: &SoakBenchArgs,
    mut csv: Option<&mut Csv>,
) -> Result<(Vec<SoakSample>, u64)> {
    let total = Duration::from_secs_f64(args.warmup + args.seconds);
    let progress = crate::progress::Progress::new(total.as_secs(), "soak seconds");
    let mut pacer = Pacer::new(&stack.cfg, args.rate, args.actors);
    let start = Instant::now();
    let mut next = Duration::ZERO;
    let mut samples = Vec::new();
    while pacer.elapsed() < total {
        if start.elapsed() >= next {
            next += Duration::from_secs(1);
            let s = sample(stack, start)?;
            if let Some(csv) = csv.as_deref_mut() {
                csv.row(&s)?;
            }
            samples.push(s);
            progress.set(start.elapsed().as_secs());
        }
        pacer.tick(&mut stack.actors, &stack.watch)?;
    }
    progress.finish();
    Ok((samples, pacer.sent() * stack.cfg.actor.publish_batch as u64))
}

pub(crate) fn sample(stack: &Stack, start: Instant) -> Result<SoakSample> {
    let rss = |i: usize| {
        stack
            .roles
            .0
            .get(i)
            .and_then(|c| usage(c.id()))
            .map(|u| u.1 / 1e6)
    };
    let (replay_rss_mb, learner_rss_mb) = match (rss(0), rss(1)) {
        (Some(r), Some(l)) => (r, l),
        _ => anyhow::bail!("the replay service or the learner exited (see their logs)"),
    };
    let (r, l) = stack.watch.now().context("no status")?;
    Ok(SoakSample {
        t_s: start.elapsed().as_secs_f64(),
        replay_rss_mb,
        learner_rss_mb,
        accepted: r.env_steps,
        sampled: r.table.samples,
        updates: l.updates,
        pending_batches: r.pending_batches,
        waiting_queries: r.waiting_queries,
        gaps: r.gaps(),
        rejected: r.rejected.rejected,
    })
}

/// Least-squares slope of `y` over `x`.
pub fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    if n < 2.0 {
        return 0.0;
    }
    let (mx, my) = (
        points.iter().map(|p| p.0).sum::<f64>() / n,
        points.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx == 0.0 { 0.0 } else { sxy / sxx }
}

/// Per-second rates of a counter in whole windows of `WINDOW_S` samples: (median, slowest
/// over median).
fn windows(samples: &[SoakSample], counter: fn(&SoakSample) -> u64) -> (f64, f64) {
    let mut rates: Vec<f64> = samples
        .windows(WINDOW_S + 1)
        .step_by(WINDOW_S)
        .map(|w| {
            let (a, b) = (&w[0], &w[WINDOW_S]);
            (counter(b) - counter(a)) as f64 / (b.t_s - a.t_s)
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    let median = rates.get(rates.len() / 2).copied().unwrap_or(0.0);
    let slowest = rates.first().copied().unwrap_or(0.0);
    (median, if median > 0.0 { slowest / median } else { 0.0 })
}

pub(crate) fn report(
    args: &SoakBenchArgs,
    all: &[SoakSample],
    samples_per_insert: f64,
    batch: usize,
) -> Result<SoakReport> {
    // Samples are in time order: the measurement is the tail after the warm-up.
    let start = all.partition_point(|s| s.t_s < args.warmup);
    let measured = &all[start..];
    let (first, last) = match (measured.first(), measured.last()) {
        (Some(a), Some(b)) if measured.len() > WINDOW_S => (a, b),
        _ => anyhow::bail!("too few samples after the warm-up"),
    };
    let per_min = |f: fn(&SoakSample) -> f64| {
        slope(&measured.iter().map(|s| (s.t_s, f(s))).collect::<Vec<_>>()) * 60.0
    };
    // Batches held back for the rate limiter are bounded memory by design (at most
    // `MAX_HELD_TRANSITIONS`, and refused past it), not growth; an allocator keeps what the
    // queue once took. So the replay's growth is fitted to its resident memory less the
    // queue's high-water mark up to each sample: what the queue explains is taken out sample
    // by sample, and the allowance stays a constant.
    let held_mb = |batches: usize| {
        (batches * batch * latentdrive_common::wire::TRANSITION_BYTES) as f64 / 1e6
    };
    let mut high_water = all[..start]
        .iter()
        .map(|s| s.pending_batches)
        .max()
        .unwrap_or(0);
    let unexplained: Vec<(f64, f64)> = measured
        .iter()
        .map(|s| {
            high_water = high_water.max(s.pending_batches);
            (s.t_s, s.replay_rss_mb - held_mb(high_water))
        })
        .collect();
    let replay_slope = slope(&unexplained) * 60.0;
    let learner_slope = per_min(|s| s.learner_rss_mb);
    let (ingest, ingest_slowest) = windows(measured, |s| s.accepted);
    let (sampled, sampled_slowest) = windows(measured, |s| s.sampled);
    let minutes = (last.t_s - first.t_s) / 60.0;
    let max_pending = all.iter().map(|s| s.pending_batches).max().unwrap_or(0);
    let failures = verdict(
        [
            ("replay", replay_slope, first.replay_rss_mb),
            ("learner", learner_slope, first.learner_rss_mb),
        ],
        minutes,
        [("ingest", ingest_slowest), ("sampling", sampled_slowest)],
    );
    Ok(SoakReport {
        actors: args.actors,
        offered_per_actor: args.rate,
        samples_per_insert,
        warmup_s: args.warmup,
        measured_s: last.t_s - first.t_s,
        replay_rss_mb_start: first.replay_rss_mb,
        replay_rss_mb_end: last.replay_rss_mb,
        replay_rss_mb_per_min: replay_slope,
        learner_rss_mb_start: first.learner_rss_mb,
        learner_rss_mb_end: last.learner_rss_mb,
        learner_rss_mb_per_min: learner_slope,
        ingest_per_sec_median: ingest,
        ingest_slowest_window: ingest_slowest,
        samples_per_sec_median: sampled,
        samples_slowest_window: sampled_slowest,
        updates_per_sec: (last.updates - first.updates) as f64 / (last.t_s - first.t_s),
        max_pending_batches: max_pending,
        max_waiting_queries: all.iter().map(|s| s.waiting_queries).max().unwrap_or(0),
        gaps: last.gaps,
        rejected: last.rejected,
        sent_transitions: None,
        accepted_transitions: None,
        failures,
    })
}

/// What fails the soak: a role's memory (MB per minute, MB at the start) that grew past its
/// allowance over `minutes`, or a rate whose slowest window fell below [`STEADY_SHARE`] of the
/// median.
fn verdict(memory: [(&str, f64, f64); 2], minutes: f64, rates: [(&str, f64); 2]) -> Vec<String> {
    let mut failures = Vec::new();
    for (role, slope, start) in memory {
        failures.extend(memory_failure(role, slope, start, minutes));
    }
    for (what, share) in rates {
        if share < STEADY_SHARE {
            failures.push(format!(
                "{what}: the slowest 10 s ran at {:.0} % of the median",
                share * 100.0
            ));
        }
    }
    failures
}

/// A process whose memory (`slope` MB per minute, `start` MB at the start) grew past its
/// allowance over `minutes`.
pub(crate) fn memory_failure(
    process: &str,
    slope: f64,
    start: f64,
    minutes: f64,
) -> Option<String> {
    let allowed = (GROWTH_SHARE * start).max(GROWTH_MB);
    (slope * minutes > allowed).then(|| {
        format!(
            "{process} memory grew {:.1} MB over {:.1} min (allowed {allowed:.1})",
            slope * minutes,
            minutes
        )
    })
}

/// Every second's sample, written (and flushed) as it is taken, so a soak cut short keeps
/// what it measured.
pub(crate) struct Csv {
    path: std::path::PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl Csv {
    const HEADER: &str = "t_s,replay_rss_mb,learner_rss_mb,accepted,sampled,updates,pending_batches,waiting_queries,gaps,rejected";

    pub(crate) fn create(path: &std::path::Path) -> Result<Csv> {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut csv = Csv {
            path: path.to_path_buf(),
            out: std::io::BufWriter::new(file),
        };
        writeln!(csv.out, "{}", Csv::HEADER)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(csv)
    }

    pub(crate) fn row(&mut self, s: &SoakSample) -> Result<()> {
        writeln!(
            self.out,
            "{:.2},{:.2},{:.2},{},{},{},{},{},{},{}",
            s.t_s,
            s.replay_rss_mb,
            s.learner_rss_mb,
            s.accepted,
            s.sampled,
            s.updates,
            s.pending_batches,
            s.waiting_queries,
            s.gaps,
            s.rejected
        )
        .and_then(|()| self.out.flush())
        .with_context(|| format!("writing {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_slope_of_a_line_is_its_slope() {
        let line: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, 3.0 + 0.25 * i as f64)).collect();
        assert!((slope(&line) - 0.25).abs() < 1e-12);
        let flat: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, 7.0)).collect();
        assert_eq!(slope(&flat), 0.0);
        assert_eq!(slope(&[(1.0, 2.0)]), 0.0);
    }

    fn at(t: usize, accepted: u64) -> SoakSample {
        SoakSample {
            t_s: t as f64,
            replay_rss_mb: 100.0,
            learner_rss_mb: 200.0,
            accepted,
            sampled: accepted * 10,
            updates: t as u64,
            pending_batches: 0,
            waiting_queries: 0,
            gaps: 0,
            rejected: 0,
        }
    }

    #[test]
    fn a_stalled_window_is_found() {
        // 1000/s, but nothing between 20 s and 30 s.
        let samples: Vec<SoakSample> = (0..=40)
            .map(|t| at(t, 1000 * (t.min(20) + t.saturating_sub(30)) as u64))
            .collect();
        let (median, slowest) = windows(&samples, |s| s.accepted);
        assert_eq!(median, 1000.0);
        assert_eq!(slowest, 0.0);
        let args = SoakBenchArgs {
            actors: 1,
            rate: 100.0,
            samples_per_insert: None,
            warmup: 0.0,
            seconds: 40.0,
            json: true,
            check: true,
            csv: None,
            processes: false,
            envs: 1,
        };
        let r = report(&args, &samples, 512.0, 64).unwrap();
        assert_eq!(r.failures.len(), 2, "{:?}", r.failures);
        // Memory growth past the allowance is a failure too.
        let growing: Vec<SoakSample> = (0..=40)
            .map(|t| SoakSample {
                replay_rss_mb: 100.0 + t as f64,
                ..at(t, 1000 * t as u64)
            })
            .collect();
        let r = report(&args, &growing, 512.0, 64).unwrap();
        assert_eq!(r.failures.len(), 1, "{:?}", r.failures);
        assert!(
            r.failures[0].starts_with("replay memory grew 40.0 MB"),
            "{:?}",
            r.failures
        );
        assert!((r.replay_rss_mb_per_min - 60.0).abs() < 1e-9);
        // Unless the batches held back for the limiter grew with it (30 more batches of 64
        // transitions of 544 bytes a second: 1.04 MB/s against 1 MB/s grown).
        let holding: Vec<SoakSample> = growing
            .iter()
            .map(|s| SoakSample {
                pending_batches: 30 * s.t_s as usize,
                ..s.clone()
            })
            .collect();
        let r = report(&args, &holding, 512.0, 64).unwrap();
        assert!(r.failures.is_empty(), "{:?}", r.failures);
        // A queue that was already that long does not explain growth: the allowance does not
        // grow with the queue.
        let long_queue: Vec<SoakSample> = growing
            .iter()
            .map(|s| SoakSample {
                pending_batches: 1200,
                ..s.clone()
            })
            .collect();
        let r = report(&args, &long_queue, 512.0, 64).unwrap();
        assert_eq!(r.failures.len(), 1, "{:?}", r.failures);
    }
}
