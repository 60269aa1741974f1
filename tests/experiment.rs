//! `latentdrive experiment` on the smoke plan, end to end: train, evaluate, table, curves;
//! then again, which resumes (skips the finished run) instead of training twice; then with a
//! larger budget, which trains the run on from its checkpoint. `--report-only` rewrites the
//! tables from what finished.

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

#[test]
fn the_smoke_plan_runs_end_to_end_and_writes_a_well_formed_table() {
    let (dir, plan_path) = smoke_plan("experiment", &[]);
    let run = || experiment(&[], &plan_path);
    let out = run();
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = std::fs::read_to_string(dir.join("out/results.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3, "header + one row per evaluation: {csv}");
    let header: Vec<&str> = lines[0].split(',').collect();
    assert_eq!(header[0], "config");
    for row in &lines[1..] {
        let f: Vec<&str> = row.split(',').collect();
        assert_eq!(f.len(), header.len(), "{row}");
        assert_eq!(f[0], "paper");
        let success: f64 = f[6].parse().unwrap();
        assert!((0.0..=1.0).contains(&success));
    }
    assert!(
        csv.contains(",right-turn,clear,") && csv.contains(",left-turn,clear,"),
        "{csv}"
    );
    let md = std::fs::read_to_string(dir.join("out/results.md")).unwrap();
    assert!(
        md.starts_with("| config |") && md.lines().count() == 4,
        "{md}"
    );
    assert!(dir.join("out/curves-right-turn.png").exists());
    // The run keeps its final policy beside its result, and the result names it.
    let run_dir = dir.join("out/paper/right-turn/seed-1");
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("result.json")).unwrap())
            .unwrap();
    let policy = PathBuf::from(result["checkpoint"].as_str().unwrap());
    assert_eq!(policy, run_dir.join("policy"));
    for f in ["online.safetensors", "config.toml", "learner_state.json"] {
        let len = std::fs::metadata(policy.join(f)).unwrap().len();
        assert!(len > 0, "{f}");
    }
    // --report-only rewrites the tables and curves from the finished run, training nothing.
    let csv_path = dir.join("out/results.csv");
    std::fs::remove_file(&csv_path).unwrap();
    std::fs::remove_file(dir.join("out/curves-right-turn.png")).unwrap();
    let out = experiment(&["--report-only"], &plan_path);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(!stdout.contains("training"), "{stdout}");
    assert_eq!(std::fs::read_to_string(&csv_path).unwrap(), csv);
    assert!(dir.join("out/curves-right-turn.png").exists());
    // Again: the finished run is not trained twice.
    let out = run();
    assert!(out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("done before"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // A larger budget continues the run from its checkpoint instead of starting over.
    let result_path = dir.join("out/paper/right-turn/seed-1/result.json");
    let steps = |path: &Path| -> (u64, u64) {
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        (
            r["env_steps"].as_u64().unwrap(),
            r["max_steps"].as_u64().unwrap(),
        )
    };
    let (first_steps, first_budget) = steps(&result_path);
    assert_eq!(first_budget, 400);
    assert!(first_steps >= 400, "{first_steps}");
    let plan = std::fs::read_to_string(&plan_path)
        .unwrap()
        .replace("max_steps = 400", "max_steps = 800");
    std::fs::write(&plan_path, plan).unwrap();
    let out = run();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("training 800 steps (resumed)"), "{stdout}");
    let (steps_after, budget_after) = steps(&result_path);
    assert_eq!(budget_after, 800);
    assert!(
        steps_after >= 800 && steps_after > first_steps,
        "{first_steps} -> {steps_after}"
    );
    // A run folder without checkpoints (stopped before the first, or its checkpoints left on
    // another machine) and without a result starts over, with a fresh learning curve.
    std::fs::remove_file(&result_path).unwrap();
    std::fs::remove_dir_all(run_dir.join("learner/checkpoints")).unwrap();
    let csv_path = run_dir.join("episodes.csv");
    let mut stale = std::fs::read_to_string(&csv_path).unwrap();
    stale.push_str("stale row of an earlier attempt\n");
    std::fs::write(&csv_path, stale).unwrap();
    let out = run();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("training 800 steps\n"), "{stdout}");
    let csv = std::fs::read_to_string(&csv_path).unwrap();
    assert!(!csv.contains("stale row"), "{csv}");
    assert_eq!(csv.lines().filter(|l| l.starts_with("t_ms")).count(), 1);
    assert!(result_path.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--jobs 2` trains two runs at once: each keeps its own folder, result and progress label,
/// and the table has both.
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
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Both started before either finished: the second run's start comes before the first
    // run's evaluation.
    let started_2 = stdout
        .find("[2/2] paper / right-turn / seed 2: training 400 steps")
        .expect(&stdout);
    let eval_1 = stdout.find("[1/2] eval right-turn / clear").expect(&stdout);
    assert!(started_2 < eval_1, "{stdout}");
    assert!(stdout.contains("[2/2] eval right-turn / clear"), "{stdout}");
    for seed in [1u64, 2] {
        let run = dir.join(format!("out/paper/right-turn/seed-{seed}"));
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("result.json")).unwrap())
                .unwrap();
        assert_eq!(r["seed"].as_u64(), Some(seed));
        // Each run's replay counted its own actors' steps only (the runs' keys are apart).
        let steps = r["env_steps"].as_u64().unwrap();
        assert!((400..800).contains(&steps), "seed {seed}: {steps} steps");
        assert!(run.join("policy/online.safetensors").exists());
    }
    let csv = std::fs::read_to_string(dir.join("out/results.csv")).unwrap();
    let seeds: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap())
        .collect();
    assert_eq!(seeds, ["1", "2"], "{csv}");
    let md = std::fs::read_to_string(dir.join("out/results.md")).unwrap();
    assert!(
        md.contains("| paper | right-turn | right-turn | clear | 2 |"),
        "{md}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
