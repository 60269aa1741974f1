//! Running a plan: the runs it lacks, some at a time, each trained and then evaluated on the
//! cells it lacks.

use super::plan::{
    Plan, PlanConfig, RunFilter, TrainOn, check_plan, mix_families, run_config, run_dir,
};
use super::report::{write_curves, write_tables};
use super::result::{RunResult, finished_result, success_curve, write_result};
use crate::evaluate::Driver;
use crate::progress::Progress;
use crate::train::{TrainOptions, train};
use anyhow::{Context, Result};
use latentdrive_common::config::{Config, TrackKind, Weather};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

/// Runs the plan (skipping finished runs, and those `only` leaves out when it names any), `jobs`
/// runs at a time, writing the results table and curves after each run. The runs start in the
/// plan's order (seed by seed); with `jobs` > 1
/// each run's progress lines start with its `[i/n]`. A failed run stops new ones from starting;
/// the runs in flight finish and keep their results, then the error is returned.
pub fn run(
    base: &Config,
    plan: &Plan,
    jobs: u64,
    only: &[RunFilter],
    shutdown: Arc<AtomicBool>,
) -> Result<Vec<RunResult>> {
    check_plan(plan)?;
    anyhow::ensure!(jobs >= 1, "jobs must be at least 1");
    let runs = plan.runs();
    for f in only {
        anyhow::ensure!(
            runs.iter().any(|&(pc, _, seed)| f.selects(pc, seed)),
            "--only {f}: no run of the plan has that configuration and seed (configurations: {})",
            plan.configs
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let (slots, todo) = survey(base, plan, &runs, only)?;
    let pool = Pool::new(plan, &runs, todo, slots, jobs);
    std::thread::scope(|scope| {
        for _ in 0..pool.workers {
            scope.spawn(|| pool.work(&shutdown));
        }
    });
    if let Some(e) = pool
        .first_error
        .into_inner()
        .unwrap_or_else(PoisonError::into_inner)
    {
        return Err(e);
    }
    if shutdown.load(Ordering::SeqCst) {
        anyhow::bail!("stopped; run the same command again to continue");
    }
    let results: Vec<RunResult> = pool
        .slots
        .into_inner()
        .unwrap_or_else(PoisonError::into_inner)
        .into_iter()
        .flatten()
        .collect();
    write_tables(plan, &results)?;
    write_curves(plan)?;
    Ok(results)
}

/// A plan's run: its configuration, training track and seed.
type PlanRun<'a> = (&'a PlanConfig, TrainOn, u64);
/// Each run's result, in plan order (`None` until it has one).
type Slots = Vec<Option<RunResult>>;
/// The runs to do: their index in the plan's and their configuration.
type Todo = Vec<(usize, Config)>;

/// Each run's result, in plan order (the finished ones; `None` for the others), and the runs
/// to do; the others are said to be done or not selected.
fn survey(
    base: &Config,
    plan: &Plan,
    runs: &[PlanRun<'_>],
    only: &[RunFilter],
) -> Result<(Slots, Todo)> {
    let n = runs.len();
    let mut slots: Slots = Vec::with_capacity(n);
    let mut todo = Vec::new();
    for (i, &(pc, track, seed)) in runs.iter().enumerate() {
        let cfg = run_config(base, plan, pc, track, seed)?;
        let done = run_dir(plan, pc, track, seed).join("result.json");
        let before = finished_result(&done, cfg.run.max_steps)?;
        let missing = before.as_ref().map_or(usize::MAX, |r| {
            missing_cells(plan, pc, track, &cfg, r).len()
        });
        let selected = only.is_empty() || only.iter().any(|f| f.selects(pc, seed));
        let what = match missing {
            0 => Some("done before"),
            _ if !selected => Some("not selected (--only)"),
            _ => None,
        };
        if let Some(what) = what {
            crate::progress!(
                "[{}/{n}] {} / {} / seed {seed}: {what}",
                i + 1,
                pc.name,
                track
            );
        } else {
            todo.push((i, cfg));
        }
        slots.push(before);
    }
    Ok((slots, todo))
}

/// The runs to do, shared by the worker threads: each takes the next run until none is left,
/// one failed or a stop was asked for.
struct Pool<'a> {
    plan: &'a Plan,
    runs: &'a [PlanRun<'a>],
    todo: Todo,
    /// Each run's result: the finished ones now, the others as they finish.
    slots: Mutex<Slots>,
    next: AtomicUsize,
    first_error: Mutex<Option<anyhow::Error>>,
    failed: AtomicBool,
    workers: usize,
    /// Several runs share the terminal: their lines are labelled.
    parallel: bool,
}

impl<'a> Pool<'a> {
    fn new(
        plan: &'a Plan,
        runs: &'a [PlanRun<'a>],
        todo: Todo,
        slots: Slots,
        jobs: u64,
    ) -> Pool<'a> {
        Pool {
            plan,
            runs,
            parallel: jobs > 1 && todo.len() > 1,
            workers: (jobs as usize).min(todo.len()),
            todo,
            slots: Mutex::new(slots),
            next: AtomicUsize::new(0),
            first_error: Mutex::new(None),
            failed: AtomicBool::new(false),
        }
    }

    /// One worker: runs until none is left, one failed or a stop was asked for.
    fn work(&self, shutdown: &Arc<AtomicBool>) {
        let n = self.runs.len();
        loop {
            if self.failed.load(Ordering::SeqCst) || shutdown.load(Ordering::SeqCst) {
                break;
            }
            let Some((i, cfg)) = self.todo.get(self.next.fetch_add(1, Ordering::SeqCst)) else {
                break;
            };
            let (pc, track, seed) = self.runs[*i];
            let tag = format!("[{}/{n}]", i + 1);
            let label = self.parallel.then(|| tag.clone());
            let outcome = run_one(
                self.plan,
                pc,
                track,
                seed,
                cfg.clone(),
                &tag,
                label,
                shutdown,
            )
            .and_then(|result| self.finished(*i, result));
            if let Err(e) = outcome {
                let e = e.context(format!("run {} / {track} / seed {seed}", pc.name));
                if !shutdown.load(Ordering::SeqCst) && self.workers > 1 {
                    crate::progress!(
                        "{tag} failed: {e:#}; the runs in flight finish, no new one starts"
                    );
                }
                self.failed.store(true, Ordering::SeqCst);
                self.first_error
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner)
                    .get_or_insert(e);
                break;
            }
        }
    }

    /// Keeps run `i`'s result and rewrites the tables and curves: a plan stopped part way has
    /// them for what ran.
    fn finished(&self, i: usize, result: RunResult) -> Result<()> {
        let mut slots = self.slots.lock().unwrap_or_else(PoisonError::into_inner);
        slots[i] = Some(result);
        let results: Vec<RunResult> = slots.iter().flatten().cloned().collect();
        write_tables(self.plan, &results)?;
        write_curves(self.plan)
    }
}

/// One run: `train` (resumed from its checkpoint when it has one), the kept policy, the
/// evaluations, and its `result.json`. `tag` is its `[i/n]`; `label` is set when several runs
/// share the terminal.
#[allow(clippy::too_many_arguments)]
fn run_one(
    plan: &Plan,
    pc: &PlanConfig,
    track: TrainOn,
    seed: u64,
    cfg: Config,
    tag: &str,
    label: Option<String>,
    shutdown: &Arc<AtomicBool>,
) -> Result<RunResult> {
    let dir = run_dir(plan, pc, track, seed);
    let done = dir.join("result.json");
    let mut result = match finished_result(&done, cfg.run.max_steps)? {
        // Trained before: only evaluations the plan gained since (or that a stop cut off).
        Some(result) => result,
        None => train_run(plan, pc, track, seed, &cfg, tag, label.as_deref(), shutdown)?,
    };
    let prefix = label
        .as_deref()
        .map(|l| format!("{l} "))
        .unwrap_or("  ".into());
    let cells = missing_cells(plan, pc, track, &cfg, &result);
    if cells.is_empty() {
        return Ok(result);
    }
    let episodes = pc.eval_episodes(plan);
    crate::progress!(
        "{tag} {} / {} / seed {seed}: {} evaluations of {episodes} episodes",
        pc.name,
        track,
        cells.len(),
    );
    let driver = Driver::load(&cfg, Path::new(&result.checkpoint))?;
    for (et, ew) in cells {
        if shutdown.load(Ordering::SeqCst) {
            anyhow::bail!("stopped; run the same command again to continue");
        }
        let progress = if label.is_none() {
            driver.progress(episodes)
        } else {
            Progress::hidden()
        };
        let report = driver.evaluate(et, ew, episodes, None, &progress)?;
        crate::progress!(
            "{prefix}eval {} / {}: success {:.0}%",
            et,
            ew,
            report.success_rate * 100.0
        );
        // A cell evaluated before with fewer episodes gives way to this one.
        result
            .evals
            .retain(|e| !(e.track == report.track && e.weather == report.weather));
        result.evals.push(report);
        // Each evaluation is kept as it finishes: a stop loses at most the one in progress.
        write_result(&done, &result)?;
    }
    Ok(result)
}

/// Trains one run (resumed from its checkpoint when it has one), keeps its final policy and
/// writes its `result.json`, with no evaluations yet.
#[allow(clippy::too_many_arguments)]
fn train_run(
    plan: &Plan,
    pc: &PlanConfig,
    track: TrainOn,
    seed: u64,
    cfg: &Config,
    tag: &str,
    label: Option<&str>,
    shutdown: &Arc<AtomicBool>,
) -> Result<RunResult> {
    let dir = run_dir(plan, pc, track, seed);
    let done = dir.join("result.json");
    if done.exists() {
        // The plan's budget grew since: train on from the last checkpoint.
        std::fs::remove_file(&done).with_context(|| format!("removing {}", done.display()))?;
    }
    let resume = dir.join("learner/checkpoints").exists();
    crate::progress!(
        "{tag} {} / {} / seed {seed}: training {} steps{}",
        pc.name,
        track,
        cfg.run.max_steps,
        if resume { " (resumed)" } else { "" }
    );
    let summary = train(
        cfg.clone(),
        TrainOptions {
            in_process: false,
            resume,
            label: label.map(str::to_string),
            verbose: false,
            quiet: false,
        },
        shutdown.clone(),
    )?;
    if shutdown.load(Ordering::SeqCst) {
        anyhow::bail!("stopped; run the same command again to continue");
    }
    let checkpoint = summary
        .checkpoint
        .clone()
        .context("the run left no checkpoint")?;
    // The final policy, kept beside the result in the folder shape of models/policy-*, so
    // that a run's table entry can be re-evaluated once the checkpoints are gone.
    let kept = dir.join("policy");
    latentdrive_policy::folder::copy(Path::new(&checkpoint), &kept)?;
    let (_, reached) = success_curve(&dir, 0.9);
    let (_, reached_95) = success_curve(&dir, 0.95);
    let result = RunResult {
        config: pc.name.clone(),
        track: track.to_string(),
        seed,
        env_steps: summary.env_steps,
        max_steps: Some(cfg.run.max_steps),
        seconds: summary.seconds,
        steps_to_90: reached.map(|r| r.0),
        seconds_to_90: reached.map(|r| r.1),
        steps_to_95: reached_95.map(|r| r.0),
        seconds_to_95: reached_95.map(|r| r.1),
        evals: Vec::new(),
        checkpoint: kept.display().to_string(),
    };
    write_result(&done, &result)?;
    Ok(result)
}

/// The plan's evaluation cells that `result` lacks or has with fewer episodes than `pc` asks
/// for, weather by weather (every track in clear first, in the plan's orders), so that an
/// evaluation cut short has whole weathers.
pub(super) fn missing_cells(
    plan: &Plan,
    pc: &PlanConfig,
    track: TrainOn,
    cfg: &Config,
    result: &RunResult,
) -> Vec<(TrackKind, Weather)> {
    let eval_tracks = match track {
        _ if !plan.eval_tracks.is_empty() => plan.eval_tracks.clone(),
        TrainOn::Track(kind) => vec![kind],
        TrainOn::Mix => mix_families(cfg),
    };
    let episodes = pc.eval_episodes(plan);
    let mut cells = Vec::new();
    for &ew in &plan.eval_weathers {
        for &et in &eval_tracks {
            let has = result.evals.iter().any(|e| {
                e.track == et.to_string() && e.weather == ew.to_string() && e.episodes >= episodes
            });
            if !has {
                cells.push((et, ew));
            }
        }
    }
    cells
}
