//! `[run]`: a run's name and folder.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// `[run]`: where a run lives and what it is called on the network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Run name: the second element of every key expression (`latentdrive/<name>/…`).
    pub name: String,
    /// Run folder: config, metrics, plots, checkpoints, logs, replay snapshots.
    pub dir: String,
    /// Stop after this many environment steps, all actors together (0: no limit).
    pub max_steps: u64,
    /// Actor processes `latentdrive train` starts on this machine.
    pub actors: usize,
}

impl Default for RunConfig {
    /// `[run]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().run.clone()
    }
}

/// Whether a run name is usable inside key expressions: 1–64 of `[A-Za-z0-9_-]`.
pub fn valid_run_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

impl RunConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !valid_run_name(&self.name) {
            return Err(invalid(
                "run.name",
                format!(
                    "`{}` must be 1–64 characters of A–Z, a–z, 0–9, _ and -",
                    self.name
                ),
            ));
        }
        if self.dir.is_empty() {
            return Err(invalid("run.dir", "must not be empty"));
        }
        if self.actors > 64 {
            return Err(invalid(
                "run.actors",
                "at most 64 actor processes on one machine",
            ));
        }
        Ok(())
    }
}
