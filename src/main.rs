//! The `latentdrive` command: parses arguments, sets up logging, runs the subcommand.

use clap::Parser;

fn main() -> std::process::ExitCode {
    // Before any thread exists: Mesa's Vulkan loader complains on every start when
    // XDG_RUNTIME_DIR is unset (headless machines, containers).
    latentdrive::logging::ensure_runtime_dir();
    let cli = latentdrive::cli::Cli::parse();
    latentdrive::logging::init(cli.verbose);
    match latentdrive::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // `latentdrive … | head`: the reader has what it wanted.
        Err(e) if latentdrive::output::is_stdout_closed(&e) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
