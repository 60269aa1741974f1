//! `[eval]`: greedy evaluation.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// Training episodes' track seeds lie in `[TRAINING_SEEDS_START, 2⁶⁴)` (the actor's
/// `episode_seed`); evaluation seeds, `eval.seed` and the episodes after it, lie below
/// [`EVAL_SEEDS_END`], so no evaluation ever drives a training track.
pub const TRAINING_SEEDS_START: u64 = 1 << 63;

/// `eval.seed` must lie below this: `eval.seed + eval.episodes` (at most 2³² − 1 more) then
/// stays below [`TRAINING_SEEDS_START`].
pub const EVAL_SEEDS_END: u64 = 1 << 62;

/// `[eval]`: greedy evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Episodes per evaluation.
    pub episodes: u32,
    /// First track seed of the evaluation episodes: below 2⁶², apart from every training seed.
    pub seed: u64,
    /// Environments evaluated together.
    pub envs: usize,
    /// Groups the environments are split into: while one group's cameras render, the next
    /// group's frames are encoded and its actions chosen (1: one group, nothing overlapped).
    /// The results do not depend on it.
    pub lanes: usize,
}

impl EvalConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.episodes == 0 {
            return Err(invalid("eval.episodes", "must be at least 1"));
        }
        if self.envs == 0 || self.envs > 256 {
            return Err(invalid("eval.envs", "must be between 1 and 256"));
        }
        if !(1..=2).contains(&self.lanes) {
            return Err(invalid("eval.lanes", "must be 1 or 2"));
        }
        if self.seed >= EVAL_SEEDS_END {
            return Err(invalid(
                "eval.seed",
                "must be below 2^62 (4611686018427387904): training episodes use the seeds from 2^63 on",
            ));
        }
        Ok(())
    }
}

impl Default for EvalConfig {
    /// `[eval]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().eval.clone()
    }
}
