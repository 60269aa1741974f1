//! The `latentdrive` command line: one binary whose subcommands wire the crates together.

pub mod cli;
pub mod commands;
pub mod logging;

pub use commands::run;
