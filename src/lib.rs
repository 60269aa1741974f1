//! The `latentdrive` command line: one binary whose subcommands wire the crates together.
//!
//! - [`commands`]: each subcommand, a thin layer over a crate's library.
//! - [`roles`]: a run's roles as values, run in this process or as child processes.
//! - [`train`]: the whole system on one machine; [`experiment`]: plans of runs.
//! - [`evaluate`]: greedy evaluation of a policy folder (`eval`, `experiment`, tests).
//! - [`colocated`]: the learner's in-process replay table, where the two crates meet.
//! - [`scaling`]: the wall-clock to 95 % predicted against actor processes.
//! - [`monitor`], [`bench`], [`plots`], [`progress`], [`output`], [`logging`].

pub mod bench;
pub mod cli;
pub mod colocated;
pub mod commands;
pub mod evaluate;
pub mod experiment;
pub mod logging;
pub mod monitor;
pub mod output;
pub mod plots;
pub mod progress;
pub mod roles;
pub mod scaling;
pub mod train;

pub use commands::run;

// The benches' paths before they moved into `bench/`.
pub use bench::{loop_ as bench_loop, scale as bench_scale, soak as bench_soak};
