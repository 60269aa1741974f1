//! The `latentdrive` command: parses arguments, sets up logging, runs the subcommand.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = latentdrive::cli::Cli::parse();
    latentdrive::logging::init(cli.verbose);
    match latentdrive::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
