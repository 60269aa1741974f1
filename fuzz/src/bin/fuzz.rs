//! The AFL++ harness, built and run by `scripts/fuzz.sh`:
//! - `latentdrive-fuzz <target>` feeds each input AFL++ makes to that target (persistent mode);
//! - `latentdrive-fuzz --seeds DIR` writes every target's seed inputs to `DIR/<target>/`.

use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if let [flag, dir] = args.as_slice()
        && flag == "--seeds"
    {
        if let Err(e) = write_seeds(Path::new(dir)) {
            eprintln!("latentdrive-fuzz: cannot write seeds to {dir}: {e}");
            std::process::exit(1);
        }
        return;
    }
    let Some(target) = args.first().and_then(|n| latentdrive_fuzz::target(n)) else {
        let names: Vec<_> = latentdrive_fuzz::TARGETS.iter().map(|t| t.name).collect();
        eprintln!(
            "usage: latentdrive-fuzz <target> | --seeds DIR\ntargets: {}",
            names.join(", ")
        );
        std::process::exit(2);
    };
    afl::fuzz!(|data: &[u8]| {
        (target.run)(data);
    });
}

fn write_seeds(dir: &Path) -> std::io::Result<()> {
    for (target, name, bytes) in latentdrive_fuzz::seeds() {
        let folder = dir.join(target);
        std::fs::create_dir_all(&folder)?;
        std::fs::write(folder.join(name), bytes)?;
    }
    Ok(())
}
