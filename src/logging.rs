//! Process setup: `tracing` to standard error, filtered by `RUST_LOG`; by default LatentDrive's
//! own info logs and every library's warnings (zenoh's info lines only with `-v`).

use std::io::IsTerminal;
use tracing_subscriber::EnvFilter;

/// The filter without `RUST_LOG`: LatentDrive's crates (targets `latentdrive*`) at info and
/// everything else at warn; `verbose`: LatentDrive's at debug and the libraries' at info.
/// zenoh's admin space is held at error: it warns ("Unable to find transport for link event")
/// when a link event arrives for a transport that gossip has already replaced, which is how
/// `train`'s peers find each other, and says nothing a user can act on.
pub fn default_filter(verbose: bool) -> &'static str {
    if verbose {
        "info,latentdrive=debug,wgpu_core=warn,wgpu_hal=warn,naga=warn"
    } else {
        "warn,latentdrive=info,zenoh::api::admin=error"
    }
}

/// Installs the global subscriber.
pub fn init(verbose: bool) {
    let filter = EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| EnvFilter::new(default_filter(verbose)));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}

/// Points `XDG_RUNTIME_DIR` at a private folder when it is unset. Call it first in `main`,
/// while the process has a single thread (changing the environment is unsound otherwise).
pub fn ensure_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let dir = std::env::temp_dir().join("latentdrive-runtime");
    if std::fs::create_dir_all(&dir).is_ok() {
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        // SAFETY: called at the start of `main`, before any other thread is spawned.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
    }
}
