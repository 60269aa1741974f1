//! The plan file: its configurations, tracks and seeds; each run's configuration and folder.

use anyhow::{Context, Result};
use latentdrive_common::config::{Config, TrackKind, Weather};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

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

pub(super) fn default_weathers() -> Vec<Weather> {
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
    pub(super) fn seeds<'a>(&'a self, plan: &'a Plan) -> &'a [u64] {
        self.seeds.as_deref().unwrap_or(&plan.seeds)
    }

    pub(super) fn max_steps(&self, plan: &Plan) -> u64 {
        self.max_steps.unwrap_or(plan.max_steps)
    }

    pub(super) fn eval_episodes(&self, plan: &Plan) -> usize {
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
pub(super) fn slug(name: &str) -> String {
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

pub(super) fn run_dir(plan: &Plan, pc: &PlanConfig, track: TrainOn, seed: u64) -> PathBuf {
    Path::new(&plan.dir)
        .join(slug(&pc.name))
        .join(track.name())
        .join(format!("seed-{seed}"))
}

/// `--only NAME` or `--only NAME/SEED`: the runs of one configuration (by its name or folder
/// name), or of one of its seeds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunFilter {
    pub config: String,
    pub seed: Option<u64>,
}

impl RunFilter {
    pub(super) fn selects(&self, pc: &PlanConfig, seed: u64) -> bool {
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
pub(super) fn check_plan(plan: &Plan) -> Result<()> {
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
