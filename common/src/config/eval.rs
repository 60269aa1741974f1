//! `[eval]`: greedy evaluation.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// `[eval]`: greedy evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes per evaluation.
    pub episodes: u32,
    /// First track seed of the evaluation episodes (kept apart from training seeds).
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
        Ok(())
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            episodes: 100,
            seed: 1_000_000,
            envs: 16,
            lanes: 2,
        }
    }
}
