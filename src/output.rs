//! What the command prints on stdout.
//!
//! `println!` panics when stdout is a closed pipe (`latentdrive eval … | head -1`). Print-only
//! commands write through [`outln!`](crate::outln) instead: a closed stdout becomes
//! [`StdoutClosed`], which `main` treats as a quiet, successful end (as `grep` or `rg` do).
//! Long jobs (`train`, `experiment`) print their progress lines through
//! [`progress!`](crate::progress), which never stops the job: the run folder, not stdout, holds
//! what a run produces.

use std::fmt;
use std::io::{self, Write};

/// Stdout was closed by its reader (a closed pipe): nothing more can be printed.
#[derive(Debug)]
pub struct StdoutClosed;

impl fmt::Display for StdoutClosed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("stdout was closed by its reader")
    }
}

impl std::error::Error for StdoutClosed {}

/// One line on stdout. Any failure other than a closed pipe is returned as itself.
pub fn line(args: fmt::Arguments<'_>) -> anyhow::Result<()> {
    match write_line(args) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => Err(StdoutClosed.into()),
        Err(e) => Err(anyhow::Error::new(e).context("writing to stdout")),
    }
}

/// One progress line on stdout, for long jobs: a stdout that cannot be written to (closed pipe,
/// full disk) loses the line but never stops the job.
pub fn progress_line(args: fmt::Arguments<'_>) {
    let _ = write_line(args);
}

fn write_line(args: fmt::Arguments<'_>) -> io::Result<()> {
    let mut out = io::stdout().lock();
    out.write_fmt(args)?;
    out.write_all(b"\n")?;
    out.flush()
}

/// Whether an error is (or was caused by) a closed stdout.
pub fn is_stdout_closed(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<StdoutClosed>())
}

/// `println!` for print-only commands: evaluates to `anyhow::Result<()>`, to be `?`-ed.
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::output::line(format_args!($($arg)*))
    };
}

/// `println!` for the progress lines of long jobs: never fails, never panics.
#[macro_export]
macro_rules! progress {
    ($($arg:tt)*) => {
        $crate::output::progress_line(format_args!($($arg)*))
    };
}
