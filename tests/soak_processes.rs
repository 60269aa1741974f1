//! The soak with real actor processes, short: four `latentdrive actor` processes (one
//! environment each: simulating, rendering, encoding) against one replay service and one
//! learner for 20 s after a 15 s warm-up (`latentdrive bench soak --processes`; the 16-process,
//! 10-minute run is the same command, recorded in BENCHMARKS.md). At the end the actors are
//! stopped and every transition each one made must have been accepted exactly once.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn four_actor_processes_deliver_every_transition_exactly_once() {
    let dir = std::env::temp_dir().join(format!("ld-soak-processes-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (out, err) = (dir.join("report.json"), dir.join("stderr.log"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_latentdrive"))
        .args([
            "bench",
            "soak",
            "--processes",
            "--actors",
            "4",
            "--envs",
            "1",
        ])
        .args(["--warmup", "15", "--seconds", "20", "--json", "--check"])
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out).unwrap())
        .stderr(std::fs::File::create(&err).unwrap())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(240);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "the soak did not end within 240 s:\n{}",
                std::fs::read_to_string(&err).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let stderr = std::fs::read_to_string(&err).unwrap_or_default();
    let text = std::fs::read_to_string(&out).unwrap();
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
