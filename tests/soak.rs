//! The soak, short: 64 light actor sessions against one replay service and one learner for
//! 40 s after a 20 s warm-up (`latentdrive bench soak`; the 10-minute run is the same command
//! with its defaults, recorded in BENCHMARKS.md). Memory of both roles stays within the
//! verdict's allowance, ingest and sampling never stall for 10 s, few sample queries wait, and
//! nothing is lost or refused.

mod support;

use std::process::{Command, Stdio};
use std::time::Duration;

/// The learner's updates/s alone on this machine, now (`bench learner`, one thread, 4 s): what
/// the soak's learner rate is held against.
fn learner_alone() -> f64 {
    let out = Command::new(env!("CARGO_BIN_EXE_latentdrive"))
        .args(["bench", "learner", "--json"])
        .env("LATENTDRIVE_BENCH_THREADS", "1")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["updates_per_sec"].as_f64().unwrap()
}

/// The least share of [`learner_alone`] the soak's learner must keep while it serves 64 actor
/// sessions on the same cores: measured 0.13–0.2 on 2 cores (150–200 updates/s against
/// 1 100), so a learner three times slower, or one that stalls, fails.
const LEARNER_SHARE_FLOOR: f64 = 0.05;

#[test]
fn sixty_four_actors_hold_memory_and_rates_steady() {
    let alone = learner_alone();
    let dir = std::env::temp_dir().join(format!("ld-soak-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (out, err, csv) = (
        dir.join("report.json"),
        dir.join("stderr.log"),
        dir.join("soak.csv"),
    );
    let mut soak = Command::new(env!("CARGO_BIN_EXE_latentdrive"));
    soak.args(["bench", "soak", "--actors", "64", "--warmup", "20"])
        .args(["--seconds", "40", "--json", "--check", "--csv"])
        .arg(&csv);
    let ran = support::run_within(soak, &out, &err, Duration::from_secs(240));
    let (status, text, stderr) = (ran.status, ran.stdout, ran.stderr);
    assert!(status.success(), "{status}: {text}\n{stderr}");
    let r: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k} missing: {r}"));
    assert_eq!(r["failures"], serde_json::json!([]), "{r}");
    assert_eq!(f("actors"), 64.0);
    assert!(f("measured_s") >= 35.0, "{r}");
    // Learning and ingest went on all along. The rates depend on the machine (a busy CI
    // machine runs the learner at a fifth of BENCHMARKS.md's pace), so the learner is held
    // against itself alone on the same machine just before, and ingest to the rate limiter's
    // contract: inserts follow the learner's updates, batch size × updates ÷ samples per
    // insert (config/default.toml: 512 and 512), within a factor of two.
    assert!(
        f("updates_per_sec") >= LEARNER_SHARE_FLOOR * alone,
        "the learner ran at {:.0} updates/s, {:.3} of its {alone:.0} alone: {r}",
        f("updates_per_sec"),
        f("updates_per_sec") / alone
    );
    assert!(f("ingest_slowest_window") >= 0.5, "{r}");
    let held = f("updates_per_sec") * 512.0 / f("samples_per_insert");
    let ratio = f("ingest_per_sec_median") / held;
    assert!(
        (0.5..=2.0).contains(&ratio),
        "ingest {ratio:.2}× the limiter's rate: {r}"
    );
    // The actors heed the flow signal: nothing is refused. That is the contract, and it can
    // fail: the actors offer 64 × 100 transitions/s against an ingest the learner holds near
    // 100/s, so an actor that ignored the signal would run past the replay's bound on held-back
    // transitions (`MAX_HELD_TRANSITIONS`) within seconds and have batches refused (`rejected`
    // below; the replay refuses past that bound, so no separate check of the queue's length
    // is needed). How much is held back on the way depends on how late the signal arrives on
    // a busy machine (101 batches in BENCHMARKS.md's 10-minute soak, 274 and 729 on CI).
    let bound = latentdrive_replay::ingest::MAX_HELD_TRANSITIONS as f64;
    let offered = f("offered_per_actor") * f("actors");
    let seconds = f("measured_s") + f("warmup_s");
    assert!(
        (offered - f("ingest_per_sec_median")) * seconds > 2.0 * bound,
        "the offered load would not reach the refusal bound: {r}"
    );
    assert!(f("max_waiting_queries") <= 8.0, "{r}");
    assert_eq!((f("gaps"), f("rejected")), (0.0, 0.0), "{r}");
    // A sample every second, both roles alive.
    let rows = std::fs::read_to_string(&csv).unwrap();
    assert!(rows.lines().count() >= 55, "{} rows", rows.lines().count());
    let _ = std::fs::remove_dir_all(&dir);
}
