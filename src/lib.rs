//! The `latentdrive` command line: one binary whose subcommands wire the crates together.

pub mod bench;
pub mod cli;
pub mod commands;
pub mod experiment;
pub mod logging;
pub mod monitor;
pub mod output;
pub mod plots;
pub mod train;

pub use commands::run;
