//! `latentdrive experiment` on the smoke plan, end to end: train, evaluate, table, curves;
//! then again, which resumes (skips the finished run) instead of training twice; then with a
//! larger budget, which trains the run on from its checkpoint; a plan that gains a weather
//! evaluates only the new cells. `--report-only` rewrites the tables from what finished.

use latentdrive::evaluate::Driver;
use latentdrive::experiment::{ResultRow, RunResult};
use latentdrive::progress::Progress;
use latentdrive_common::config::{TrackKind, Weather};
use latentdrive_common::messages::{EpisodeRecord, read_csv};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A fresh folder `latentdrive-<name>-<pid>` in the temp dir holding `plan.toml`: the smoke plan
/// writing to `<folder>/out`, with each `(from, to)` edit applied (every `from` must be there).
fn smoke_plan(name: &str, edits: &[(&str, &str)]) -> (PathBuf, PathBuf) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = std::env::temp_dir().join(format!("latentdrive-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = format!("dir = \"{}\"", dir.join("out").display());
    let mut plan = std::fs::read_to_string(root.join("config/plans/smoke.toml")).unwrap();
    for (from, to) in [("dir = \"runs/experiments/smoke\"", out.as_str())]
        .iter()
        .chain(edits)
    {
        assert!(plan.contains(from), "the smoke plan no longer has `{from}`");
        plan = plan.replace(from, to);
    }
    let plan_path = dir.join("plan.toml");
    std::fs::write(&plan_path, plan).unwrap();
    (dir, plan_path)
}

/// `latentdrive experiment <args> --plan <plan>`, from the repository root.
fn experiment(args: &[&str], plan: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_latentdrive"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("experiment")
        .args(args)
        .arg("--plan")
        .arg(plan)
        .output()
        .unwrap()
}

fn result(path: &Path) -> RunResult {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn rows(path: &Path) -> Vec<ResultRow> {
    read_csv(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A run's `episodes.csv`, every row of which must read.
fn episodes(run: &Path) -> Vec<EpisodeRecord> {
    read_csv(&std::fs::read_to_string(run.join("episodes.csv")).unwrap()).unwrap()
}

#[test]
fn the_smoke_plan_runs_end_to_end_and_writes_a_well_formed_table() {
    let (dir, plan_path) = smoke_plan("experiment", &[]);
    let run = || experiment(&[], &plan_path);
    let edit_plan = |from: &str, to: &str| {
        let plan = std::fs::read_to_string(&plan_path).unwrap();
        std::fs::write(&plan_path, plan.replace(from, to)).unwrap();
    };
    let out = run();
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let csv_path = dir.join("out/results.csv");
    let table = rows(&csv_path);
    assert_eq!(table.len(), 2, "one row per evaluation: {table:?}");
    for row in &table {
        assert_eq!((row.config.as_str(), row.seed), ("paper", 1));
        assert!((0.0..=1.0).contains(&row.success_rate), "{row:?}");
        assert_eq!(row.eval_weather, "clear");
    }
    let tracks: Vec<&str> = table.iter().map(|r| r.eval_track.as_str()).collect();
    assert_eq!(tracks, ["right-turn", "left-turn"]);
    let md = std::fs::read_to_string(dir.join("out/results.md")).unwrap();
    assert!(
        md.starts_with("| config |") && md.lines().count() == 4,
        "{md}"
    );
    assert!(dir.join("out/curves-right-turn.png").exists());
    // The run keeps its final policy beside its result, and the result names it.
    let run_dir = dir.join("out/paper/right-turn/seed-1");
    let result_path = run_dir.join("result.json");
    let first = result(&result_path);
    let policy = PathBuf::from(&first.checkpoint);
    assert_eq!(policy, run_dir.join("policy"));
    let saved = latentdrive_policy::folder::load(&policy, &Default::default()).unwrap();
    // (Its state is the learner's at its last checkpoint.)
    let state = saved.state.unwrap();
    assert!(state.updates > 0 && state.env_steps > 0, "{state:?}");
    // The table's figures are the kept policy's: evaluated again on the same cells (greedy,
    // on the evaluation seeds, so deterministic), it gives the same episodes.
    let driver = Driver::load(&Default::default(), &policy).unwrap();
    for (row, eval) in table.iter().zip(&first.evals) {
        let track: TrackKind = row.eval_track.parse().unwrap();
        let again = driver
            .evaluate(track, Weather::Clear, 1, None, &Progress::hidden())
            .unwrap();
        // The same episodes to the last outcome; the means to float rounding (the lanes'
        // episodes may be summed in another order).
        assert_eq!(
            (
                &again.outcomes,
                again.episodes,
                &again.track,
                &again.weather
            ),
            (&eval.outcomes, eval.episodes, &eval.track, &eval.weather),
            "{} evaluated again",
            row.eval_track
        );
        for (a, b) in [
            (again.success_rate, eval.success_rate),
            (again.own_lane_fraction, eval.own_lane_fraction),
            (again.mean_abs_dsteer, eval.mean_abs_dsteer),
            (again.mean_return, eval.mean_return),
            (again.crash_rate, eval.crash_rate),
            (again.mean_length, eval.mean_length),
        ] {
            assert!(
                (a - b).abs() <= 1e-9 * b.abs().max(1.0),
                "{again:?} against {eval:?}"
            );
        }
        assert!(
            (row.success_rate - again.success_rate).abs() < 1e-9,
            "{row:?}"
        );
        // (results.csv rounds returns to two decimals.)
        assert!(
            (row.mean_return - again.mean_return).abs() <= 0.005 + 1e-9,
            "{row:?}"
        );
    }
    let curve = episodes(&run_dir);
    // --report-only rewrites the tables and curves from the finished run, training nothing.
    let csv = std::fs::read_to_string(&csv_path).unwrap();
    std::fs::remove_file(&csv_path).unwrap();
    std::fs::remove_file(dir.join("out/curves-right-turn.png")).unwrap();
    let out = experiment(&["--report-only"], &plan_path);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert_eq!(std::fs::read_to_string(&csv_path).unwrap(), csv);
    assert!(dir.join("out/curves-right-turn.png").exists());
    assert_eq!(episodes(&run_dir), curve, "nothing trained");
    // Again: the finished run is not trained twice.
    let out = run();
    assert!(out.status.success());
    assert_eq!(
        result(&result_path),
        first,
        "the result is the one of before"
    );
    assert_eq!(episodes(&run_dir), curve, "nothing trained");
    // The plan gains a weather: the trained run is evaluated on its new cells only, nothing
    // is trained, and the cells of before stay as they were.
    edit_plan(
        "eval_weathers = [\"clear\"]",
        "eval_weathers = [\"clear\", \"sunset\"]",
    );
    let out = run();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let grown = result(&result_path);
    assert_eq!(grown.evals[..2], first.evals[..]);
    let added: Vec<(&str, &str)> = grown.evals[2..]
        .iter()
        .map(|e| (e.track.as_str(), e.weather.as_str()))
        .collect();
    assert_eq!(added, [("right-turn", "sunset"), ("left-turn", "sunset")]);
    assert_eq!(
        (grown.env_steps, grown.seconds),
        (first.env_steps, first.seconds)
    );
    assert_eq!(episodes(&run_dir), curve, "nothing trained");
    assert_eq!(rows(&csv_path).len(), 4, "the table has the new cells");
    // `--only` naming no run of the plan is an error that lists the configurations.
    let out = experiment(&["--only", "paper/9"], &plan_path);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("--only paper/9")
            && err.contains("configurations: paper"),
        "{err}"
    );
    // A larger budget continues the run from its checkpoint instead of starting over.
    assert_eq!(first.max_steps, Some(400));
    assert!(first.env_steps >= 400, "{}", first.env_steps);
    edit_plan("max_steps = 400", "max_steps = 1600");
    let out = run();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let after = result(&result_path);
    assert_eq!(after.max_steps, Some(1600));
    assert!(
        after.env_steps >= 1600 && after.env_steps > first.env_steps,
        "{} -> {}",
        first.env_steps,
        after.env_steps
    );
    // Resumed: the learning curve goes on from where it was.
    let longer = episodes(&run_dir);
    assert!(longer.len() > curve.len());
    assert_eq!(longer[..curve.len()], curve[..]);
    // A run folder without checkpoints (stopped before the first, or its checkpoints left on
    // another machine) and without a result starts over, with a fresh learning curve.
    std::fs::remove_file(&result_path).unwrap();
    std::fs::remove_dir_all(run_dir.join("learner/checkpoints")).unwrap();
    let csv_path = run_dir.join("episodes.csv");
    let mut stale = std::fs::read_to_string(&csv_path).unwrap();
    stale.push_str("stale row of an earlier attempt\n");
    std::fs::write(&csv_path, stale).unwrap();
    let out = run();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // A fresh curve: every row reads (the stale one is gone) and it starts at the beginning.
    let fresh = episodes(&run_dir);
    assert!(
        fresh[0].t_ms > longer[longer.len() - 1].t_ms,
        "the curve was appended to, not started over"
    );
    assert_eq!(result(&result_path).max_steps, Some(1600));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--jobs 2` trains two runs at once: each keeps its own folder and result, and the table has
/// both.
#[test]
fn two_runs_at_once_each_keep_their_own_results() {
    let (dir, plan_path) = smoke_plan(
        "jobs",
        &[
            ("seeds = [1]", "seeds = [1, 2]"),
            (
                "eval_tracks = [\"right-turn\", \"left-turn\"]",
                "eval_tracks = [\"right-turn\"]",
            ),
        ],
    );
    let out = experiment(&["--jobs", "2"], &plan_path);
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let mut spans = Vec::new();
    for seed in [1u64, 2] {
        let run = dir.join(format!("out/paper/right-turn/seed-{seed}"));
        let r = result(&run.join("result.json"));
        assert_eq!(r.seed, seed);
        // Each run's replay counted its own actor's steps only (the runs' keys are apart): its
        // budget of 400 and the stop's overshoot (under 500 steps: the actor runs at ~1 000
        // steps/s before learning starts), where both actors' steps would be well over 1 200.
        assert!(
            (400..1200).contains(&r.env_steps),
            "seed {seed}: {} steps",
            r.env_steps
        );
        assert!(run.join("policy/online.safetensors").exists());
        let curve = episodes(&run);
        spans.push((curve[0].t_ms, curve[curve.len() - 1].t_ms));
    }
    // Both trained at once: each run's first episode ended before the other's last.
    assert!(
        spans[1].0 < spans[0].1 && spans[0].0 < spans[1].1,
        "{spans:?}"
    );
    let seeds: Vec<u64> = rows(&dir.join("out/results.csv"))
        .iter()
        .map(|r| r.seed)
        .collect();
    assert_eq!(seeds, [1, 2]);
    let md = std::fs::read_to_string(dir.join("out/results.md")).unwrap();
    assert!(
        md.contains("| paper | right-turn | right-turn | clear | 2 |"),
        "{md}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
