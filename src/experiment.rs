//! `latentdrive experiment --plan FILE`: named configurations × training tracks × seeds, each a
//! `train` followed by greedy evaluations on the named tracks and weathers; one results table
//! (CSV and Markdown) and learning curves with the seeds' spread. A killed experiment resumes
//! where it stopped: finished runs are skipped, an unfinished one resumes from its checkpoint,
//! and a trained run evaluates only the cells it lacks (one the plan gained since, or one a
//! stop cut off: each evaluation is saved as it finishes).

use crate::evaluate::Driver;
use crate::plots::{Grid, Series, line_chart, moving_average};
use crate::progress::Progress;
use crate::train::{TrainOptions, train};
use anyhow::{Context, Result};
use latentdrive_actor::eval::EvalReport;
use latentdrive_common::config::{Config, TrackKind, Weather};
use latentdrive_common::layout::RunDir;
use latentdrive_common::messages::{EpisodeRecord, read_csv_lossy};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

/// An experiment plan (TOML).
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// Where runs and results go.
    pub dir: String,
    /// Seeds of every configuration.
    pub seeds: Vec<u64>,
    /// Tracks a policy is trained on (one policy per configuration, track and seed): a track
    /// family, or `mix` for the configuration's `sim.tracks` (one family per episode).
    pub tracks: Vec<TrainOn>,
    /// Tracks every policy is evaluated on [default: its training track; for `mix`, each
    /// family of its `sim.tracks` and the held-out one].
    #[serde(default)]
    pub eval_tracks: Vec<TrackKind>,
    /// Weathers of the evaluations [default: clear].
    #[serde(default = "default_weathers")]
    pub eval_weathers: Vec<Weather>,
    /// Greedy episodes per evaluation.
    #[serde(default = "default_episodes")]
    pub eval_episodes: usize,
    /// Environment steps of each training run.
    pub max_steps: u64,
    /// The configurations.
    #[serde(rename = "config")]
    pub configs: Vec<PlanConfig>,
}

fn default_weathers() -> Vec<Weather> {
    vec![Weather::Clear]
}

fn default_episodes() -> usize {
    50
}

/// What a run trains on: one track family, or `mix`: the families of its configuration's
/// `sim.tracks`, drawn per episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TrainOn {
    Track(TrackKind),
    Mix,
}

impl TrainOn {
    /// `mix` or the family's name (the run folder's name, the table's "trained on").
    pub fn name(self) -> &'static str {
        match self {
            TrainOn::Track(kind) => kind.name(),
            TrainOn::Mix => "mix",
        }
    }
}

impl fmt::Display for TrainOn {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for TrainOn {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "mix" {
            return Ok(TrainOn::Mix);
        }
        s.parse::<TrackKind>()
            .map(TrainOn::Track)
            .map_err(|e| format!("{e}, or mix"))
    }
}

impl Serialize for TrainOn {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for TrainOn {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

/// One named configuration: overrides of the base configuration, as a TOML table.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlanConfig {
    pub name: String,
    /// A configuration file this one starts from instead of the experiment's base (`--config`),
    /// e.g. `config/best.toml`; relative to the working directory.
    #[serde(default)]
    pub base: Option<PathBuf>,
    /// Environment steps of this configuration's runs [default: the plan's `max_steps`].
    #[serde(default)]
    pub max_steps: Option<u64>,
    /// Greedy episodes per evaluation of this configuration's runs [default: the plan's
    /// `eval_episodes`]. Cells evaluated with fewer are evaluated again.
    #[serde(default)]
    pub eval_episodes: Option<usize>,
    /// Seeds of this configuration [default: the plan's `seeds`].
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
    #[serde(default)]
    pub overrides: toml::Table,
}

impl PlanConfig {
    fn seeds<'a>(&'a self, plan: &'a Plan) -> &'a [u64] {
        self.seeds.as_deref().unwrap_or(&plan.seeds)
    }

    fn max_steps(&self, plan: &Plan) -> u64 {
        self.max_steps.unwrap_or(plan.max_steps)
    }

    fn eval_episodes(&self, plan: &Plan) -> usize {
        self.eval_episodes.unwrap_or(plan.eval_episodes)
    }
}

impl Plan {
    /// Every run as (configuration, training track, seed), seed by seed, so that a plan cut
    /// short has compared every configuration on its first seeds.
    pub fn runs(&self) -> Vec<(&PlanConfig, TrainOn, u64)> {
        let mut seeds: Vec<u64> = Vec::new();
        for pc in &self.configs {
            for &s in pc.seeds(self) {
                if !seeds.contains(&s) {
                    seeds.push(s);
                }
            }
        }
        let mut out = Vec::new();
        for seed in seeds {
            for pc in &self.configs {
                if !pc.seeds(self).contains(&seed) {
                    continue;
                }
                for &track in &self.tracks {
                    out.push((pc, track, seed));
                }
            }
        }
        out
    }
}

/// What one run produced.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
pub struct RunResult {
    pub config: String,
    pub track: String,
    pub seed: u64,
    pub env_steps: u64,
    /// The run's budget (`run.max_steps`); a plan that raises it continues the run.
    #[serde(default)]
    pub max_steps: Option<u64>,
    pub seconds: f64,
    /// Environment steps at which training success (mean of 100 episodes) first reached 90 %.
    pub steps_to_90: Option<u64>,
    pub seconds_to_90: Option<f64>,
    /// The same for 95 % (absent from results written before it was counted).
    #[serde(default)]
    pub steps_to_95: Option<u64>,
    #[serde(default)]
    pub seconds_to_95: Option<f64>,
    pub evals: Vec<EvalReport>,
    pub checkpoint: String,
}

fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// The configuration of one run: `base` with the plan's overrides, its track, seeds and folder.
pub fn run_config(
    base: &Config,
    plan: &Plan,
    pc: &PlanConfig,
    track: TrainOn,
    seed: u64,
) -> Result<Config> {
    let own_base;
    let base = match &pc.base {
        Some(path) => {
            own_base = Config::load(path)
                .with_context(|| format!("configuration `{}`: base {}", pc.name, path.display()))?;
            &own_base
        }
        None => base,
    };
    let mut table: toml::Table = toml::from_str(&base.to_toml()).context("base configuration")?;
    merge(&mut table, &pc.overrides);
    let text = toml::to_string(&table)?;
    let mut cfg =
        Config::from_toml(&text).with_context(|| format!("configuration `{}`", pc.name))?;
    let slug = slug(&pc.name);
    cfg.run.name = format!("x-{slug}-{}-{seed}", track.name())
        .chars()
        .take(64)
        .collect();
    cfg.run.dir = run_dir(plan, pc, track, seed).display().to_string();
    cfg.run.max_steps = pc.max_steps(plan);
    match track {
        TrainOn::Track(kind) => {
            cfg.sim.track = kind;
            cfg.sim.tracks.clear();
        }
        TrainOn::Mix => {
            anyhow::ensure!(
                !cfg.sim.tracks.is_empty(),
                "configuration `{}` trains on `mix`, but its sim.tracks is empty",
                pc.name
            );
            cfg.sim.track = cfg.sim.tracks[0];
        }
    }
    cfg.actor.seed = seed.wrapping_mul(1000).wrapping_add(3);
    cfg.learner.seed = seed.wrapping_mul(1000).wrapping_add(5);
    cfg.replay.seed = seed.wrapping_mul(1000).wrapping_add(11);
    cfg.validate()?;
    Ok(cfg)
}

/// A configuration name as a file and key name: runs of non-alphanumerics become one `-`.
fn slug(name: &str) -> String {
    let mut out = String::new();
    for c in name.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.is_empty() && !out.ends_with('-') {
            out.push('-');
        }
    }
    out.trim_end_matches('-').to_string()
}

fn run_dir(plan: &Plan, pc: &PlanConfig, track: TrainOn, seed: u64) -> PathBuf {
    Path::new(&plan.dir)
        .join(slug(&pc.name))
        .join(track.name())
        .join(format!("seed-{seed}"))
}

/// (environment steps, value) points of a curve.
pub type Curve = Vec<(f64, f64)>;

/// Training success over episodes.csv: (env steps, success mean of 100) points, and when it
/// first reached `level` (steps, seconds since the first episode).
pub fn success_curve(run: &Path, level: f64) -> (Curve, Option<(u64, f64)>) {
    let Ok(text) = std::fs::read_to_string(RunDir::new(run).episodes()) else {
        return (Vec::new(), None);
    };
    let (rows, _) = read_csv_lossy::<EpisodeRecord>(&text);
    let first_t = rows.first().map(|r| r.t_ms);
    let xy: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.env_steps as f64, r.success as u8 as f64))
        .collect();
    let curve = moving_average(&xy, 100);
    let reached = curve
        .iter()
        .zip(&rows)
        .enumerate()
        .find(|(i, (c, _))| *i >= 99 && c.1 >= level)
        .map(|(_, (c, r))| {
            let since = r.t_ms - first_t.unwrap_or(r.t_ms);
            (c.0 as u64, since as f64 / 1000.0)
        });
    (curve, reached)
}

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
    let n = runs.len();
    // Each run's result, in plan order: the finished ones now, the others as they finish.
    let mut slots: Vec<Option<RunResult>> = Vec::with_capacity(n);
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
    let parallel = jobs > 1 && todo.len() > 1;
    let slots = Mutex::new(slots);
    let next = AtomicUsize::new(0);
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    let failed = AtomicBool::new(false);
    let workers = (jobs as usize).min(todo.len());
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                loop {
                    if failed.load(Ordering::SeqCst) || shutdown.load(Ordering::SeqCst) {
                        break;
                    }
                    let Some((i, cfg)) = todo.get(next.fetch_add(1, Ordering::SeqCst)) else {
                        break;
                    };
                    let (pc, track, seed) = runs[*i];
                    let tag = format!("[{}/{n}]", i + 1);
                    let label = parallel.then(|| tag.clone());
                    let outcome =
                        run_one(plan, pc, track, seed, cfg.clone(), &tag, label, &shutdown)
                            .and_then(|result| {
                                let mut slots =
                                    slots.lock().unwrap_or_else(PoisonError::into_inner);
                                slots[*i] = Some(result);
                                // The tables and curves stay current: a plan stopped part way has
                                // them for what ran.
                                let results: Vec<RunResult> =
                                    slots.iter().flatten().cloned().collect();
                                write_tables(plan, &results)?;
                                write_curves(plan)
                            });
                    if let Err(e) = outcome {
                        let e = e.context(format!("run {} / {track} / seed {seed}", pc.name));
                        if !shutdown.load(Ordering::SeqCst) && workers > 1 {
                            crate::progress!(
                                "{tag} failed: {e:#}; the runs in flight finish, no new one starts"
                            );
                        }
                        failed.store(true, Ordering::SeqCst);
                        first_error
                            .lock()
                            .unwrap_or_else(PoisonError::into_inner)
                            .get_or_insert(e);
                        break;
                    }
                }
            });
        }
    });
    if let Some(e) = first_error
        .into_inner()
        .unwrap_or_else(PoisonError::into_inner)
    {
        return Err(e);
    }
    if shutdown.load(Ordering::SeqCst) {
        anyhow::bail!("stopped; run the same command again to continue");
    }
    let results: Vec<RunResult> = slots
        .into_inner()
        .unwrap_or_else(PoisonError::into_inner)
        .into_iter()
        .flatten()
        .collect();
    write_tables(plan, &results)?;
    write_curves(plan)?;
    Ok(results)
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

fn write_result(path: &Path, result: &RunResult) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(result)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// The plan's evaluation cells that `result` lacks or has with fewer episodes than `pc` asks
/// for, weather by weather (every track in clear first, in the plan's orders), so that an
/// evaluation cut short has whole weathers.
fn missing_cells(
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

/// `--only NAME` or `--only NAME/SEED`: the runs of one configuration (by its name or folder
/// name), or of one of its seeds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunFilter {
    pub config: String,
    pub seed: Option<u64>,
}

impl RunFilter {
    fn selects(&self, pc: &PlanConfig, seed: u64) -> bool {
        (self.config == pc.name || self.config == slug(&pc.name))
            && self.seed.is_none_or(|s| s == seed)
    }
}

impl std::str::FromStr for RunFilter {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (config, seed) = match s.rsplit_once('/') {
            Some((c, n)) => {
                let seed = n
                    .parse()
                    .map_err(|_| format!("`{n}` is not a seed (NAME or NAME/SEED)"))?;
                (c, Some(seed))
            }
            None => (s, None),
        };
        if config.is_empty() {
            return Err("a configuration name is needed (NAME or NAME/SEED)".into());
        }
        Ok(RunFilter {
            config: config.to_string(),
            seed,
        })
    }
}

impl fmt::Display for RunFilter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.seed {
            Some(s) => write!(f, "{}/{s}", self.config),
            None => f.write_str(&self.config),
        }
    }
}

/// The families a policy trained on `cfg`'s `sim.tracks` mix is evaluated on: those of the mix
/// and the held-out one.
pub fn mix_families(cfg: &Config) -> Vec<TrackKind> {
    let mut all = cfg.sim.tracks.clone();
    all.push(TrackKind::HELD_OUT);
    all
}

/// The run's `result.json` at `done` when it exists and covers `budget` environment steps
/// (a plan whose budget grew since trains the run on); an unreadable result is an error.
fn finished_result(done: &Path, budget: u64) -> Result<Option<RunResult>> {
    let Ok(text) = std::fs::read_to_string(done) else {
        return Ok(None);
    };
    let mut result: RunResult =
        serde_json::from_str(&text).with_context(|| format!("reading {}", done.display()))?;
    if result.steps_to_95.is_none()
        && let Some(dir) = done.parent()
    {
        // Written before 95 % was counted (or never reached): read it from the run's episodes.
        let (_, reached) = success_curve(dir, 0.95);
        (result.steps_to_95, result.seconds_to_95) = (reached.map(|r| r.0), reached.map(|r| r.1));
    }
    Ok(result
        .max_steps
        .is_none_or(|m| m >= budget)
        .then_some(result))
}

/// Rewrites the tables and curves from the plan's finished runs (those with a `result.json`
/// for the plan's current budget) without training or evaluating anything: for results
/// gathered from other machines, or after a change to how the tables or curves are drawn.
pub fn report(plan: &Plan) -> Result<Vec<RunResult>> {
    check_plan(plan)?;
    let mut results = Vec::new();
    for (pc, track, seed) in plan.runs() {
        let done = run_dir(plan, pc, track, seed).join("result.json");
        results.extend(finished_result(&done, pc.max_steps(plan))?);
    }
    write_tables(plan, &results)?;
    write_curves(plan)?;
    Ok(results)
}

/// (configuration, training track, evaluation track, evaluation weather).
type GroupKey = (String, String, String, String);

/// Mean and sample standard deviation (n − 1: three seeds are a sample of the seeds one could
/// run; 0 for a single value).
fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let m = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (m, 0.0);
    }
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, v.sqrt())
}

/// A CSV field, quoted when it holds a comma, a quote or a line break (RFC 4180).
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// One row of `results.csv`: one run's evaluation on one track and weather.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
pub struct ResultRow {
    pub config: String,
    pub train_track: String,
    pub seed: u64,
    pub eval_track: String,
    pub eval_weather: String,
    pub episodes: usize,
    pub success_rate: f64,
    pub own_lane_fraction: f64,
    pub mean_abs_dsteer: f64,
    pub mean_return: f64,
    pub crash_rate: f64,
    pub train_seconds: f64,
    pub env_steps: u64,
    pub steps_to_90: Option<u64>,
    pub seconds_to_90: Option<f64>,
    #[serde(default)]
    pub steps_to_95: Option<u64>,
    #[serde(default)]
    pub seconds_to_95: Option<f64>,
}

/// `results.csv` (one row per run and evaluation, [`ResultRow`]) and `results.md` (means ±
/// sample standard deviation over seeds).
pub fn write_tables(plan: &Plan, results: &[RunResult]) -> Result<()> {
    let dir = Path::new(&plan.dir);
    std::fs::create_dir_all(dir)?;
    let mut csv = String::from(
        "config,train_track,seed,eval_track,eval_weather,episodes,success_rate,own_lane_fraction,mean_abs_dsteer,mean_return,crash_rate,train_seconds,env_steps,steps_to_90,seconds_to_90,steps_to_95,seconds_to_95\n",
    );
    for r in results {
        for e in &r.evals {
            csv.push_str(&format!(
                "{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.2},{:.4},{:.0},{},{},{},{},{}\n",
                csv_field(&r.config),
                r.track,
                r.seed,
                e.track,
                e.weather,
                e.episodes,
                e.success_rate,
                e.own_lane_fraction,
                e.mean_abs_dsteer,
                e.mean_return,
                e.crash_rate,
                r.seconds,
                r.env_steps,
                r.steps_to_90.map_or(String::new(), |s| s.to_string()),
                r.seconds_to_90.map_or(String::new(), |s| format!("{s:.0}")),
                r.steps_to_95.map_or(String::new(), |s| s.to_string()),
                r.seconds_to_95.map_or(String::new(), |s| format!("{s:.0}"))
            ));
        }
    }
    std::fs::write(dir.join("results.csv"), csv)?;
    let mut groups: BTreeMap<GroupKey, Vec<(&RunResult, &EvalReport)>> = BTreeMap::new();
    for r in results {
        for e in &r.evals {
            groups
                .entry((
                    r.config.clone(),
                    r.track.clone(),
                    e.track.clone(),
                    e.weather.clone(),
                ))
                .or_default()
                .push((r, e));
        }
    }
    let mut md = String::from(
        "| config | trained on | evaluated on | weather | seeds | success | own lane | mean \\|Δsteer\\| | return | train time | steps to 90 % | time to 90 % | steps (time) to 95 % |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for ((c, t, et, ew), rows) in &groups {
        let col = |f: &dyn Fn(&EvalReport) -> f64| {
            mean_std(&rows.iter().map(|(_, e)| f(e)).collect::<Vec<_>>())
        };
        let (s, ss) = col(&|e| e.success_rate * 100.0);
        let (l, ls) = col(&|e| e.own_lane_fraction * 100.0);
        let (j, js) = col(&|e| e.mean_abs_dsteer);
        let (ret, rets) = col(&|e| e.mean_return);
        let (secs, _) = mean_std(
            &rows
                .iter()
                .map(|(r, _)| r.seconds / 60.0)
                .collect::<Vec<_>>(),
        );
        let (steps, time) = reached(rows, |r| r.steps_to_90.zip(r.seconds_to_90));
        let to_95 = match reached(rows, |r| r.steps_to_95.zip(r.seconds_to_95)) {
            (some, same) if some == same => some,
            (steps, time) => format!("{steps} ({time})"),
        };
        md.push_str(&format!(
            "| {c} | {t} | {et} | {ew} | {} | {s:.1} ± {ss:.1} % | {l:.1} ± {ls:.1} % | {j:.3} ± {js:.3} | {ret:.1} ± {rets:.1} | {secs:.1} min | {steps} | {time} | {to_95} |\n",
            rows.len()
        ));
    }
    std::fs::write(dir.join("results.md"), md)?;
    write_grids(plan, results)
}

/// The mean steps and minutes at which the runs' training success first reached a level
/// (`at`: steps and seconds), or "k of n runs" when not all of them reached it.
fn reached(
    rows: &[(&RunResult, &EvalReport)],
    at: impl Fn(&RunResult) -> Option<(u64, f64)>,
) -> (String, String) {
    let hits: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|(r, _)| at(r).map(|(steps, secs)| (steps as f64, secs / 60.0)))
        .collect();
    if hits.len() == rows.len() {
        let steps: Vec<f64> = hits.iter().map(|h| h.0).collect();
        let minutes: Vec<f64> = hits.iter().map(|h| h.1).collect();
        (
            format!("{:.0}", mean_std(&steps).0),
            format!("{:.1} min", mean_std(&minutes).0),
        )
    } else {
        let some = format!("{} of {} runs", hits.len(), rows.len());
        (some.clone(), some)
    }
}

/// `grid-<config>-<track>.png` for each configuration and training track evaluated in more
/// than one cell: greedy success, mean over seeds, per evaluation track (rows) and weather
/// (columns).
fn write_grids(plan: &Plan, results: &[RunResult]) -> Result<()> {
    for pc in &plan.configs {
        for &track in &plan.tracks {
            let runs: Vec<&RunResult> = results
                .iter()
                .filter(|r| r.config == pc.name && r.track == track.name())
                .collect();
            let mut rows: Vec<String> = Vec::new();
            let mut columns: Vec<String> = Vec::new();
            for e in runs.iter().flat_map(|r| &r.evals) {
                if !rows.contains(&e.track) {
                    rows.push(e.track.clone());
                }
                if !columns.contains(&e.weather) {
                    columns.push(e.weather.clone());
                }
            }
            if rows.len() * columns.len() < 2 {
                continue;
            }
            let cell = |row: &str, column: &str| {
                let xs: Vec<f64> = runs
                    .iter()
                    .flat_map(|r| &r.evals)
                    .filter(|e| e.track == row && e.weather == column)
                    .map(|e| e.success_rate * 100.0)
                    .collect();
                (!xs.is_empty()).then(|| mean_std(&xs).0)
            };
            let values = rows
                .iter()
                .map(|row| columns.iter().map(|c| cell(row, c)).collect())
                .collect();
            let title = format!(
                "{} trained on {track}: greedy success, {} seed{}",
                pc.name,
                runs.len(),
                if runs.len() == 1 { "" } else { "s" }
            );
            let grid = Grid {
                title: &title,
                rows,
                columns,
                values,
            };
            let file = format!("grid-{}-{track}.png", slug(&pc.name));
            grid.write(&Path::new(&plan.dir).join(file))?;
        }
    }
    Ok(())
}

/// The training-success curves of a configuration's finished runs on `track` (the runs the
/// table counts: `finished_result`), one per seed: a run still training (or stopped part way)
/// would pull the mean down where its curve ends.
fn finished_curves(plan: &Plan, pc: &PlanConfig, track: TrainOn) -> Result<Vec<Curve>> {
    let mut curves = Vec::new();
    for &seed in pc.seeds(plan) {
        let dir = run_dir(plan, pc, track, seed);
        if finished_result(&dir.join("result.json"), pc.max_steps(plan))?.is_some() {
            curves.push(success_curve(&dir, 0.9).0);
        }
    }
    curves.retain(|c| !c.is_empty());
    Ok(curves)
}

/// `curves-<track>.png`: training success against environment steps, each configuration's
/// mean over seeds with its minimum and maximum.
pub fn write_curves(plan: &Plan) -> Result<()> {
    for &track in &plan.tracks {
        // (name, mean, band) per configuration.
        type Curve = (String, Vec<(f64, f64)>, Vec<(f64, f64, f64)>);
        let mut series: Vec<Curve> = Vec::new();
        for pc in &plan.configs {
            let curves = finished_curves(plan, pc, track)?;
            if curves.is_empty() {
                continue;
            }
            // Resample on a common grid of environment steps.
            let grid: Vec<f64> = (0..=100)
                .map(|k| pc.max_steps(plan) as f64 * k as f64 / 100.0)
                .collect();
            let at = |c: &Vec<(f64, f64)>, x: f64| {
                c.iter()
                    .take_while(|p| p.0 <= x)
                    .last()
                    .map_or(0.0, |p| p.1)
            };
            let (mut mean, mut band) = (Vec::new(), Vec::new());
            for &x in &grid {
                let ys: Vec<f64> = curves.iter().map(|c| at(c, x)).collect();
                mean.push((x, ys.iter().sum::<f64>() / ys.len() as f64));
                band.push((
                    x,
                    ys.iter().cloned().fold(f64::INFINITY, f64::min),
                    ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
                ));
            }
            let name = if curves.len() > 1 {
                format!(
                    "{} (mean of {} seeds; shaded: min–max)",
                    pc.name,
                    curves.len()
                )
            } else {
                band.clear();
                pc.name.clone()
            };
            series.push((name, mean, band));
        }
        let s: Vec<Series<'_>> = series
            .iter()
            .map(|(n, p, b)| Series {
                name: n,
                points: p.clone(),
                band: b.clone(),
            })
            .collect();
        line_chart(
            &Path::new(&plan.dir).join(format!("curves-{}.png", track.name())),
            &format!("Training success on {track} (mean of 100 episodes)"),
            "environment steps",
            "success",
            &s,
        )?;
    }
    Ok(())
}

/// Reads a plan file.
pub fn load_plan(path: &Path) -> Result<Plan> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let plan: Plan =
        toml::from_str(&text).with_context(|| format!("{}: invalid plan", path.display()))?;
    check_plan(&plan).with_context(|| format!("{}: invalid plan", path.display()))?;
    Ok(plan)
}

/// What serde cannot check: something to run, and configuration names that stay apart as
/// folder names.
fn check_plan(plan: &Plan) -> Result<()> {
    anyhow::ensure!(!plan.configs.is_empty(), "no [[config]]");
    anyhow::ensure!(!plan.seeds.is_empty(), "no seeds");
    anyhow::ensure!(!plan.tracks.is_empty(), "no tracks");
    anyhow::ensure!(plan.eval_episodes > 0, "eval_episodes must be at least 1");
    for pc in &plan.configs {
        anyhow::ensure!(
            pc.eval_episodes != Some(0),
            "config `{}`: eval_episodes must be at least 1",
            pc.name
        );
    }
    anyhow::ensure!(plan.max_steps > 0, "max_steps must be at least 1");
    let mut seen = BTreeMap::new();
    for pc in &plan.configs {
        anyhow::ensure!(
            pc.seeds.as_ref().is_none_or(|s| !s.is_empty()),
            "config `{}` has an empty list of seeds",
            pc.name
        );
        anyhow::ensure!(
            pc.max_steps != Some(0),
            "config `{}`: max_steps must be at least 1",
            pc.name
        );
        let s = slug(&pc.name);
        anyhow::ensure!(
            !s.is_empty(),
            "config name `{}` has no letters or digits",
            pc.name
        );
        if let Some(other) = seen.insert(s.clone(), pc.name.clone()) {
            anyhow::bail!(
                "configs `{other}` and `{}` would share the folder `{s}`",
                pc.name
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spread_over_seeds_is_the_sample_standard_deviation() {
        // The paper's setting, own lane on the right turn, seeds 1–3 of the full study.
        let (m, sd) = mean_std(&[58.93, 88.58, 76.35]);
        assert!((m - 74.62).abs() < 1e-9, "{m}");
        assert!((sd - 14.9005).abs() < 1e-4, "{sd}");
        assert_eq!(mean_std(&[0.7]), (0.7, 0.0));
        assert_eq!(mean_std(&[]), (0.0, 0.0));
    }

    #[test]
    fn results_csv_reads_back_as_its_rows() {
        let dir = std::env::temp_dir().join(format!("ld-results-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let plan = Plan {
            dir: dir.display().to_string(),
            seeds: vec![1],
            tracks: vec![TrainOn::Track(TrackKind::RightTurn)],
            eval_tracks: vec![],
            eval_weathers: default_weathers(),
            eval_episodes: 5,
            max_steps: 1000,
            configs: vec![],
        };
        let eval = EvalReport {
            episodes: 5,
            success_rate: 0.8,
            own_lane_fraction: 0.5,
            mean_abs_dsteer: 0.1,
            mean_return: 400.0,
            crash_rate: 0.2,
            mean_length: 450.0,
            track: "right-turn".into(),
            weather: "clear".into(),
            outcomes: "11110".into(),
        };
        let result = RunResult {
            config: "a, b".into(),
            track: "right-turn".into(),
            seed: 3,
            env_steps: 1000,
            max_steps: Some(1000),
            seconds: 60.0,
            steps_to_90: None,
            seconds_to_90: Some(30.0),
            steps_to_95: None,
            seconds_to_95: None,
            evals: vec![eval],
            checkpoint: String::new(),
        };
        write_tables(&plan, &[result]).unwrap();
        let text = std::fs::read_to_string(dir.join("results.csv")).unwrap();
        let rows: Vec<ResultRow> = latentdrive_common::messages::read_csv(&text).unwrap();
        assert_eq!(rows.len(), 1);
        let r = &rows[0];
        assert_eq!(
            (r.config.as_str(), r.seed, r.success_rate),
            ("a, b", 3, 0.8)
        );
        assert_eq!((r.steps_to_90, r.seconds_to_90), (None, Some(30.0)));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn csv_fields_with_commas_are_quoted() {
        assert_eq!(csv_field("paper"), "paper");
        assert_eq!(csv_field("a, b"), "\"a, b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
    }

    #[test]
    fn config_names_become_tidy_folder_names() {
        assert_eq!(slug("paper"), "paper");
        assert_eq!(
            slug("shaped, 5 actions, gamma 0.99"),
            "shaped-5-actions-gamma-0-99"
        );
        assert_eq!(
            slug("ape-x (prioritized, double, 3-step)"),
            "ape-x-prioritized-double-3-step"
        );
        assert_eq!(slug("  More Actions (7) "), "more-actions-7");
    }

    #[test]
    fn every_shipped_plan_and_the_best_config_load() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let best = Config::load(&root.join("config/best.toml")).unwrap();
        assert_eq!(best.sim.actions.len(), 5);
        assert!(best.sim.lane_keeping > 0.0 && best.sim.steer_change_penalty > 0.0);
        assert!(
            !best.sim.weathers.contains(&Weather::Sunset),
            "sunset stays held out"
        );
        // The recommended encoder is shipped and loads.
        assert_eq!(best.actor.encoder, "models/encoder-augmented");
        latentdrive_perception::LatentEncoder::load(&root.join(&best.actor.encoder)).unwrap();
        let mut n = 0;
        for entry in std::fs::read_dir(root.join("config/plans")).unwrap() {
            let path = entry.unwrap().path();
            let plan = load_plan(&path).unwrap();
            for pc in &plan.configs {
                for &track in &plan.tracks {
                    run_config(&best, &plan, pc, track, plan.seeds[0])
                        .unwrap_or_else(|e| panic!("{}: {}: {e:#}", path.display(), pc.name));
                }
            }
            n += 1;
        }
        assert!(n >= 5, "{n} plans");
    }

    #[test]
    fn the_general_setting_is_the_studys_general_row() {
        // config/general.toml repeats the keys of the general plan's `prev-huber-lowlight-aug` (a
        // configuration file has no base): they may differ only in the run and the seeds.
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let general = Config::load(&root.join("config/general.toml")).unwrap();
        assert_eq!(
            general.sim.tracks,
            TrackKind::training().collect::<Vec<_>>()
        );
        assert!(!general.sim.tracks.contains(&TrackKind::HELD_OUT));
        latentdrive_perception::LatentEncoder::load(&root.join(&general.actor.encoder)).unwrap();
        let plan = load_plan(&root.join("config/plans/general.toml")).unwrap();
        let pc = plan
            .configs
            .iter()
            .find(|c| c.name == "prev-huber-lowlight-aug")
            .unwrap();
        let mut study = run_config(&Config::default(), &plan, pc, TrainOn::Mix, 1).unwrap();
        study.run = general.run.clone();
        study.sim.track = general.sim.track;
        study.actor.seed = general.actor.seed;
        study.learner.seed = general.learner.seed;
        study.replay.seed = general.replay.seed;
        assert_eq!(study, general);
    }

    #[test]
    fn the_replay_ratio_study_changes_only_the_ratio_and_the_weights_period() {
        // Its spi-512 runs are the general study's prev-huber-lowlight-aug runs, copied: the
        // same configuration, run for run (the seeds and the run's name and folder aside).
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let general = load_plan(&root.join("config/plans/general.toml")).unwrap();
        let ratio = load_plan(&root.join("config/plans/replay-ratio.toml")).unwrap();
        let base = Config::default();
        let find = |plan: &Plan, name: &str| plan.configs.iter().find(|c| c.name == name).cloned();
        let aug = find(&general, "prev-huber-lowlight-aug").unwrap();
        for seed in [1, 2, 3] {
            let mut a = run_config(&base, &general, &aug, TrainOn::Mix, seed).unwrap();
            let b = run_config(
                &base,
                &ratio,
                &find(&ratio, "spi-512").unwrap(),
                TrainOn::Mix,
                seed,
            )
            .unwrap();
            a.run = b.run.clone();
            assert_eq!(a, b);
            // The copied run was trained with exactly that configuration.
            let saved = Config::load(&root.join(&b.run.dir).join("config.toml")).unwrap();
            assert_eq!(saved, b, "seed {seed}");
        }
        for (name, spi, period) in [
            ("spi-128", 128.0, 64),
            ("spi-32", 32.0, 16),
            ("spi-8", 8.0, 4),
        ] {
            let mut c =
                run_config(&base, &ratio, &find(&ratio, name).unwrap(), TrainOn::Mix, 1).unwrap();
            let b = run_config(
                &base,
                &ratio,
                &find(&ratio, "spi-512").unwrap(),
                TrainOn::Mix,
                1,
            )
            .unwrap();
            assert_eq!(
                (c.replay.samples_per_insert, c.learner.weights_period),
                (spi, period)
            );
            // 256 environment steps between broadcasts in every row.
            assert_eq!(c.learner.weights_period as f64 * 512.0 / spi, 256.0);
            (c.replay.samples_per_insert, c.learner.weights_period) = (512.0, 256);
            c.run = b.run.clone();
            assert_eq!(c, b, "{name}");
        }
    }

    #[test]
    fn curves_count_only_finished_runs() {
        let dir = std::env::temp_dir().join(format!("ld-curves-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let plan = Plan {
            dir: dir.display().to_string(),
            seeds: vec![1, 2],
            tracks: vec![TrainOn::Track(TrackKind::RightTurn)],
            eval_tracks: vec![],
            eval_weathers: default_weathers(),
            eval_episodes: 5,
            max_steps: 1000,
            configs: vec![PlanConfig {
                name: "paper".into(),
                ..PlanConfig::default()
            }],
        };
        let pc = &plan.configs[0];
        let mut csv = String::from(
            "t_ms,actor,env,episode,track,weather,seed,return,length,crashed,success,own_lane_fraction,mean_abs_dsteer,epsilon,policy_version,env_steps\n",
        );
        for i in 0..10u64 {
            csv.push_str(&format!(
                "{},0,0,{i},right-turn,clear,7,1.0,100,false,true,0.9,0.1,0.05,1,{}\n",
                1000 + i,
                100 * (i + 1)
            ));
        }
        for seed in [1, 2] {
            let run = run_dir(&plan, pc, TrainOn::Track(TrackKind::RightTurn), seed);
            std::fs::create_dir_all(&run).unwrap();
            std::fs::write(run.join("episodes.csv"), &csv).unwrap();
        }
        // Seed 1 finished, seed 2 is still training.
        let result = trained("paper", "right-turn", vec![]);
        std::fs::write(
            run_dir(&plan, pc, TrainOn::Track(TrackKind::RightTurn), 1).join("result.json"),
            serde_json::to_vec(&result).unwrap(),
        )
        .unwrap();
        let curves = finished_curves(&plan, pc, TrainOn::Track(TrackKind::RightTurn)).unwrap();
        assert_eq!(curves.len(), 1);
        assert_eq!(curves[0].len(), 10);
        assert_eq!(curves[0][9], (1000.0, 1.0));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn plans_with_clashing_or_empty_names_are_refused() {
        let plan = |names: &[&str]| Plan {
            dir: "x".into(),
            seeds: vec![1],
            tracks: vec![TrainOn::Track(TrackKind::RightTurn)],
            eval_tracks: vec![],
            eval_weathers: default_weathers(),
            eval_episodes: 5,
            max_steps: 100,
            configs: names
                .iter()
                .map(|n| PlanConfig {
                    name: n.to_string(),
                    ..PlanConfig::default()
                })
                .collect(),
        };
        assert!(check_plan(&plan(&["paper", "barrier-aware reward"])).is_ok());
        assert!(check_plan(&plan(&["more actions", "more-actions"])).is_err());
        assert!(check_plan(&plan(&["(!)"])).is_err());
        assert!(check_plan(&plan(&[])).is_err());
    }

    /// A seed-1 run of 1 000 steps, trained, with these evaluations.
    fn trained(config: &str, track: &str, evals: Vec<EvalReport>) -> RunResult {
        RunResult {
            config: config.into(),
            track: track.into(),
            seed: 1,
            env_steps: 1000,
            max_steps: Some(1000),
            seconds: 1.0,
            steps_to_90: None,
            seconds_to_90: None,
            steps_to_95: None,
            seconds_to_95: None,
            evals,
            checkpoint: String::new(),
        }
    }

    #[test]
    fn only_selects_a_configuration_or_one_of_its_seeds() {
        let f = |s: &str| s.parse::<RunFilter>();
        let pc = PlanConfig {
            name: "Best wide".into(),
            ..Default::default()
        };
        let all = f("best-wide").unwrap();
        assert_eq!(all.seed, None);
        assert!(all.selects(&pc, 1) && all.selects(&pc, 3));
        assert!(f("Best wide").unwrap().selects(&pc, 2), "by name too");
        let two = f("best-wide/2").unwrap();
        assert_eq!(
            (two.to_string().as_str(), two.seed),
            ("best-wide/2", Some(2))
        );
        assert!(two.selects(&pc, 2) && !two.selects(&pc, 3));
        assert!(!f("best").unwrap().selects(&pc, 2));
        assert!(f("best/two").unwrap_err().contains("not a seed"));
        assert!(f("/2").is_err() && f("").is_err());
    }

    #[test]
    fn a_trained_run_lacks_exactly_the_cells_the_plan_gained() {
        let plan: Plan = toml::from_str(
            r#"
dir = "x"
seeds = [1]
tracks = ["mix"]
eval_weathers = ["clear", "sunset"]
max_steps = 1000
[[config]]
name = "paper"
[config.overrides.sim]
tracks = ["straight", "hairpin"]
"#,
        )
        .unwrap();
        let cfg = run_config(&Config::default(), &plan, &plan.configs[0], TrainOn::Mix, 1).unwrap();
        let cell = |t: &str, w: &str| EvalReport {
            track: t.into(),
            weather: w.into(),
            episodes: plan.eval_episodes,
            ..Default::default()
        };
        let mut result = trained(
            "paper",
            "mix",
            vec![cell("straight", "clear"), cell("town", "sunset")],
        );
        use {TrackKind as T, Weather as W};
        // The mix's families and the held-out one, weather by weather, in the plan's order.
        assert_eq!(
            missing_cells(&plan, &plan.configs[0], TrainOn::Mix, &cfg, &result),
            [
                (T::Hairpin, W::Clear),
                (T::Town, W::Clear),
                (T::Straight, W::Sunset),
                (T::Hairpin, W::Sunset),
            ]
        );
        result.evals = ["straight", "hairpin", "town"]
            .iter()
            .flat_map(|t| [cell(t, "clear"), cell(t, "sunset")])
            .collect();
        let pc = &plan.configs[0];
        assert!(missing_cells(&plan, pc, TrainOn::Mix, &cfg, &result).is_empty());
        // A configuration that asks for more episodes lacks every cell evaluated with fewer.
        let more = PlanConfig {
            eval_episodes: Some(plan.eval_episodes + 1),
            ..pc.clone()
        };
        assert_eq!(
            missing_cells(&plan, &more, TrainOn::Mix, &cfg, &result).len(),
            6
        );
        result.evals[1].episodes = plan.eval_episodes + 1;
        assert_eq!(
            missing_cells(&plan, &more, TrainOn::Mix, &cfg, &result).len(),
            5
        );
    }

    #[test]
    fn runs_go_seed_by_seed_and_honour_each_configs_seeds_steps_and_base() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let plan: Plan = toml::from_str(&format!(
            r#"
dir = "x"
seeds = [1, 2]
tracks = ["right-turn", "left-turn"]
max_steps = 1000
[[config]]
name = "paper"
max_steps = 3000
[[config]]
name = "best"
base = "{}"
seeds = [2, 7]
[config.overrides.learner]
gamma = 0.5
"#,
            root.join("config/best.toml").display()
        ))
        .unwrap();
        check_plan(&plan).unwrap();
        let order: Vec<(String, &str, u64)> = plan
            .runs()
            .iter()
            .map(|(pc, t, s)| (pc.name.clone(), t.name(), *s))
            .collect();
        let want = [
            ("paper", "right-turn", 1),
            ("paper", "left-turn", 1),
            ("paper", "right-turn", 2),
            ("paper", "left-turn", 2),
            ("best", "right-turn", 2),
            ("best", "left-turn", 2),
            ("best", "right-turn", 7),
            ("best", "left-turn", 7),
        ];
        assert_eq!(
            order,
            want.iter()
                .map(|(c, t, s)| (c.to_string(), *t, *s))
                .collect::<Vec<_>>()
        );
        let paper_base = Config::default();
        let paper = run_config(
            &paper_base,
            &plan,
            &plan.configs[0],
            TrainOn::Track(TrackKind::RightTurn),
            1,
        )
        .unwrap();
        assert_eq!(paper.run.max_steps, 3000);
        assert_eq!(paper.sim.actions, paper_base.sim.actions);
        let best = run_config(
            &paper_base,
            &plan,
            &plan.configs[1],
            TrainOn::Track(TrackKind::LeftTurn),
            7,
        )
        .unwrap();
        assert_eq!(best.run.max_steps, 1000);
        assert_eq!(best.sim.actions.len(), 5, "from config/best.toml");
        assert_eq!(
            best.learner.gamma, 0.5,
            "overrides apply on top of the base file"
        );
        assert_eq!(best.sim.track, TrackKind::LeftTurn);
        let bad: Plan = toml::from_str(
            "dir = \"x\"\nseeds = [1]\ntracks = [\"right-turn\"]\nmax_steps = 10\n[[config]]\nname = \"a\"\nseeds = []\n",
        )
        .unwrap();
        assert!(check_plan(&bad).is_err());
    }

    #[test]
    fn a_mix_trains_on_its_configurations_tracks_and_is_named_mix() {
        let plan: Plan = toml::from_str(
            r#"
dir = "x"
seeds = [1]
tracks = ["mix", "curvy"]
max_steps = 1000
[[config]]
name = "general"
[config.overrides.sim]
tracks = ["s-bend", "hairpin", "random"]
[[config]]
name = "one"
"#,
        )
        .unwrap();
        check_plan(&plan).unwrap();
        let base = Config::default();
        let mix = run_config(&base, &plan, &plan.configs[0], TrainOn::Mix, 1).unwrap();
        assert_eq!(
            mix.sim.tracks,
            [TrackKind::SBend, TrackKind::Hairpin, TrackKind::Random]
        );
        assert!(
            mix.run.dir.ends_with("general/mix/seed-1"),
            "{}",
            mix.run.dir
        );
        let curvy = TrainOn::Track(TrackKind::Curvy);
        let one = run_config(&base, &plan, &plan.configs[0], curvy, 1).unwrap();
        assert!(
            one.sim.tracks.is_empty(),
            "a named track trains on that track alone"
        );
        assert_eq!(one.sim.track, TrackKind::Curvy);
        let err = run_config(&base, &plan, &plan.configs[1], TrainOn::Mix, 1).unwrap_err();
        assert!(
            format!("{err:#}").contains("sim.tracks is empty"),
            "{err:#}"
        );
        let unknown = toml::from_str::<Plan>(
            "dir = \"x\"\nseeds = [1]\ntracks = [\"moon\"]\nmax_steps = 10\n[[config]]\nname = \"a\"\n",
        );
        assert!(format!("{}", unknown.unwrap_err()).contains("or mix"));
    }
}
