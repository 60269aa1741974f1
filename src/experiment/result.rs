//! What a run leaves in its folder: `result.json` ([`RunResult`]) and the training-success
//! curve read from its `episodes.csv`.

use crate::plots::moving_average;
use anyhow::{Context, Result};
use latentdrive_actor::eval::EvalReport;
use latentdrive_common::layout::RunDir;
use latentdrive_common::messages::{EpisodeRecord, read_csv_lossy};
use serde::{Deserialize, Serialize};
use std::path::Path;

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

/// The run's `result.json` at `done` when it exists and covers `budget` environment steps
/// (a plan whose budget grew since trains the run on); an unreadable result is an error.
pub(super) fn finished_result(done: &Path, budget: u64) -> Result<Option<RunResult>> {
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

pub(super) fn write_result(path: &Path, result: &RunResult) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(result)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}
