//! The rate limiter's flat-out mode (`replay.samples_per_insert_bounds`) against a real replay
//! service and learner, fed by synthetic actor sessions through a router (`latentdrive bench
//! scale`): with one slow actor the learner samples no more than the upper bound allows; with
//! actors the learner can serve at a ratio inside the bounds nobody waits (at a fixed ratio of
//! 512 they would wait most of the time); with more actors than the lower bound allows they
//! wait, and a learner stopped under that load lets at most two tolerances of transitions in.

mod support;

use std::process::Command;
use std::time::Duration;

/// The window of the limiter in these runs (inserts), small against what a run inserts so that
/// the bounds are visible in a 10-second measurement.
const TOLERANCE: f64 = 100.0;

/// `latentdrive bench scale` with the bounds and these arguments; its JSON report.
fn scale(dir: &std::path::Path, bounds: [f64; 2], args: &[&str]) -> serde_json::Value {
    let config = dir.join(format!("flat-{}-{}.toml", bounds[0], args.join("-")));
    std::fs::write(
        &config,
        format!(
            "[replay]\nsamples_per_insert_bounds = [{:?}, {:?}]\nrate_tolerance = {TOLERANCE:?}\n",
            bounds[0], bounds[1]
        ),
    )
    .unwrap();
    let (out, err) = (config.with_extension("json"), config.with_extension("log"));
    let mut scale = Command::new(env!("CARGO_BIN_EXE_latentdrive"));
    scale
        .arg("--config")
        .arg(&config)
        .args(["bench", "scale", "--json"])
        .args(args);
    let ran = support::run_within(scale, &out, &err, Duration::from_secs(120));
    let (status, text, stderr) = (ran.status, ran.stdout, ran.stderr);
    assert!(status.success(), "{status}: {text}\n{stderr}");
    let r: serde_json::Value =
        serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{e}: {text}\n{stderr}"));
    assert_eq!(r["gaps"], 0, "{r}");
    assert_eq!(r["rejected"], 0, "{r}");
    r
}

fn f(r: &serde_json::Value, k: &str) -> f64 {
    r[k].as_f64().unwrap_or_else(|| panic!("{k} missing: {r}"))
}

/// How far the ratio measured over `seconds` may stray past a bound `b`: the limiter's window
/// (two tolerances at `b` per insert) spread over the inserts measured.
fn slack(r: &serde_json::Value, b: f64, seconds: f64) -> f64 {
    2.0 * b * TOLERANCE / (f(r, "accepted_transitions_per_sec") * seconds)
}

#[test]
fn the_flat_out_limiter_holds_its_bounds_with_one_and_many_actors_and_a_stopped_learner() {
    let dir = std::env::temp_dir().join(format!("ld-flat-out-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let common = ["--warmup", "6", "--seconds"];

    // One actor offering 100 transitions/s: the learner could make ~300 updates/s, but 512
    // samples per insert allow 100 (measured at 1 actor: 373–466 per insert over 10–30 s).
    let one = scale(
        &dir,
        [4.0, 512.0],
        &[&common[..], &["20", "--actors", "1", "--rate", "100"]].concat(),
    );
    let held = f(&one, "samples_per_insert_held");
    assert!(held <= 512.0 + slack(&one, 512.0, 20.0), "one actor: {one}");
    assert!(f(&one, "paused_fraction") < 0.05, "one actor waited: {one}");

    // Four actors offering 2 000/s: the learner needs ≥ 16 updates/s to keep 4 per insert, so
    // nobody waits (at a fixed 512 per insert the actors would wait ~85 % of the time); the
    // learner runs flat out and the ratio is whatever it can serve.
    let four = scale(
        &dir,
        [4.0, 512.0],
        &[&common[..], &["10", "--actors", "4", "--rate", "500"]].concat(),
    );
    let held = f(&four, "samples_per_insert_held");
    assert!(
        (4.0 - slack(&four, 4.0, 10.0)..=512.0).contains(&held),
        "four actors: {four}"
    );
    assert!(
        f(&four, "paused_fraction") < 0.05,
        "four actors waited: {four}"
    );
    // (The offered rate is nominal: four paced synthetic actors on a busy 2-core machine were
    // seen offering 1 799/s, with nothing paused, rejected or missing. Waiting is bounded
    // above, and every run's gaps and rejections are asserted zero in `scale`; this bounds the
    // pacing.)
    assert!(
        f(&four, "accepted_transitions_per_sec") > 0.85 * 2000.0,
        "four actors: not all accepted: {four}"
    );

    // Sixteen actors offering 8 000/s against a lower bound of 128 (the compose stack's): the
    // learner would need 2 000 updates of 512/s, about twice what the fastest machine measured
    // makes alone (1 132, BENCHMARKS.md; at a lower bound of 32 it needed 500, which a fast
    // machine's learner made, and then nobody waited), so the actors wait and the ratio holds at
    // 128. Then the learner stops for 5 s: at most two tolerances get in (and what the batches
    // in flight pay for: the learner's 4 sample requests, 512 / 128 inserts each).
    let many = scale(
        &dir,
        [128.0, 512.0],
        &[
            &common[..],
            &[
                "10",
                "--actors",
                "16",
                "--rate",
                "500",
                "--stop-learner",
                "5",
            ],
        ]
        .concat(),
    );
    let held = f(&many, "samples_per_insert_held");
    assert!(
        held >= 128.0 - slack(&many, 128.0, 10.0),
        "sixteen actors: {many}"
    );
    assert!(
        f(&many, "paused_fraction") > 0.1,
        "sixteen actors never waited: {many}"
    );
    let stopped = &many["learner_stopped"];
    let inserted = stopped["inserted_transitions"]
        .as_u64()
        .expect("inserted_transitions");
    assert!(
        inserted as f64 <= 2.0 * TOLERANCE + 4.0 * 512.0 / 128.0,
        "a stopped learner let {inserted} transitions in: {many}"
    );
    assert!(stopped["paused_fraction"].as_f64().unwrap() > 0.5, "{many}");
    let _ = std::fs::remove_dir_all(&dir);
}
