//! The fuzz targets without the fuzzer: every seed made from today's formats is accepted by its
//! decoder (so the fuzzer starts deep in each), and every committed input (the corpus AFL++
//! grew, and the regressions: inputs that once failed) runs through its target without a
//! panic.

use latentdrive_fuzz::{TARGETS, seeds, target};
use std::path::{Path, PathBuf};

fn inputs(folder: &str, target: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(folder)
        .join(target);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

#[test]
fn every_seed_is_accepted_by_its_decoder() {
    let seeds = seeds();
    for t in TARGETS {
        assert!(
            seeds.iter().any(|(name, _, _)| *name == t.name),
            "target {} has no seed",
            t.name
        );
    }
    for (name, file, bytes) in &seeds {
        let t = target(name).expect("a seed's target exists");
        assert!(
            (t.run)(bytes),
            "{name}/{file} is refused by its own decoder"
        );
    }
}

/// Caps this process's address space, as the fuzz run caps the harness's (`-m 1024`, here
/// more for the test harness itself): an input that makes a decoder reserve gigabytes fails
/// here too, rather than passing on a machine with memory to spare.
fn cap_memory(bytes: u64) {
    let limit = libc::rlimit {
        rlim_cur: bytes,
        rlim_max: libc::RLIM_INFINITY,
    };
    // SAFETY: setrlimit reads the struct it is given and nothing else.
    let rc = unsafe { libc::setrlimit(libc::RLIMIT_AS, &limit) };
    assert_eq!(rc, 0, "setrlimit failed");
}

#[test]
fn every_committed_input_runs_clean() {
    cap_memory(3 << 30);
    let mut total = 0;
    for t in TARGETS {
        let corpus = inputs("corpus", t.name);
        assert!(
            !corpus.is_empty(),
            "fuzz/corpus/{} is empty: run scripts/fuzz.sh",
            t.name
        );
        for path in corpus.iter().chain(&inputs("regressions", t.name)) {
            let bytes = std::fs::read(path).expect("a committed input reads");
            let run = t.run;
            let outcome = std::panic::catch_unwind(|| run(&bytes));
            assert!(outcome.is_ok(), "{} panics its target", path.display());
            total += 1;
        }
    }
    assert!(total >= TARGETS.len());
}
