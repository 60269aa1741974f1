//! The soak with real actor processes, short: four `latentdrive actor` processes (one
//! environment each: simulating, rendering, encoding) against one replay service and one
//! learner for 20 s after a 15 s warm-up (`latentdrive bench soak --processes`; the 16-process,
//! 10-minute run is the same command, recorded in BENCHMARKS.md). At the end the actors are
//! stopped and every transition each one made must have been accepted exactly once.

mod support;

use std::process::Command;
use std::time::Duration;

#[test]
fn four_actor_processes_deliver_every_transition_exactly_once() {
    let dir = std::env::temp_dir().join(format!("ld-soak-processes-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (out, err) = (dir.join("report.json"), dir.join("stderr.log"));
    let mut soak = Command::new(env!("CARGO_BIN_EXE_latentdrive"));
    soak.args([
        "bench",
        "soak",
        "--processes",
        "--actors",
        "4",
        "--envs",
        "1",
    ])
    .args(["--warmup", "15", "--seconds", "20", "--json", "--check"]);
    let ran = support::run_within(soak, &out, &err, Duration::from_secs(240));
    let (status, text, stderr) = (ran.status, ran.stdout, ran.stderr);
    assert!(status.success(), "{status}: {text}\n{stderr}");
    let r: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(r["failures"], serde_json::json!([]), "{r}");
    assert_eq!(r["actor_memory"].as_array().map(Vec::len), Some(4), "{r}");
    let delivery = r["delivery"].as_array().expect("delivery");
    assert_eq!(delivery.len(), 4, "{r}");
    for d in delivery {
        let n = |k: &str| d[k].as_u64().unwrap_or_else(|| panic!("{k} missing: {d}"));
        // Each actor made something, and all of it arrived once: none missing, none twice.
        assert!(n("made") >= 64, "{d}");
        assert_eq!(n("accepted"), n("made"), "{d}");
        assert_eq!((n("gaps"), n("dropped_batches")), (0, 0), "{d}");
        assert!(n("env_steps") >= n("made"), "{d}");
    }
    assert_eq!(
        (r["lost"].as_u64(), r["taken_twice"].as_u64()),
        (Some(0), Some(0))
    );
    assert!(r["updates_per_sec"].as_f64().unwrap_or(0.0) > 0.0, "{r}");
    let _ = std::fs::remove_dir_all(&dir);
}
