//! DQN updates per second at batch 512 (random finite transitions) with the default
//! configuration's learner (the paper's setting), printed as one JSON line
//! `{"updates_per_sec": .., "threads": .., "batch": 512, "seconds": ..}`.
//!
//! The backend's rayon pool gets `RAYON_NUM_THREADS` threads (1 when unset, as the learner
//! binary runs); the pool is sized once per process, so each thread count is its own run:
//!
//! ```text
//! cargo bench -p latentdrive-learner --bench learner                       # 1 thread
//! RAYON_NUM_THREADS=2 cargo bench -p latentdrive-learner --bench learner   # 2 threads
//! ```
//!
//! `BENCH_SECONDS` sets the timed duration (default 10). Under `cargo test` (no `--bench`
//! argument) it runs a handful of updates as a smoke test.

use latentdrive_learner::dqn::{DqnConfig, bench_updates};

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let threads = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or(1);
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
    {
        eprintln!("cannot size the thread pool: {e}");
        std::process::exit(1);
    }
    let seconds = if full {
        std::env::var("BENCH_SECONDS")
            .ok()
            .and_then(|s| s.parse::<f64>().ok())
            .unwrap_or(10.0)
    } else {
        0.0
    };
    let batch = 512;
    let rate = bench_updates(&DqnConfig::default(), batch, seconds);
    assert!(rate.is_finite() && rate > 0.0, "updates/s = {rate}");
    println!(
        "{}",
        serde_json::json!({
            "updates_per_sec": rate,
            "threads": threads,
            "batch": batch,
            "seconds": seconds,
        })
    );
}
