//! `[collect]`: recording the perception data set.

use super::{ConfigError, TrackKind, invalid};
use serde::{Deserialize, Serialize};

/// `[collect]`: recording the perception data set by random driving.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectConfig {
    /// Episodes to record (spread evenly over `tracks` and every weather preset).
    pub episodes: u32,
    /// Track families recorded (default: the original four, which every shipped encoder's
    /// data set was recorded on).
    pub tracks: Vec<TrackKind>,
    /// Record one frame in this many steps (consecutive frames are nearly identical).
    pub frame_every: u32,
    /// An episode of random driving stops after this many steps.
    pub max_episode_steps: u32,
    /// A random steering value is held for 1 to this many steps.
    pub max_hold_steps: u32,
    /// Environments driven and rendered together.
    pub envs: usize,
    /// Seed of the episode seeds and the random decisions.
    pub seed: u64,
}

impl Default for CollectConfig {
    /// `[collect]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().collect.clone()
    }
}

impl CollectConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.tracks.is_empty() || self.tracks.len() > 64 {
            return Err(invalid("collect.tracks", "needs 1 to 64 track families"));
        }
        if self.episodes == 0 {
            return Err(invalid("collect.episodes", "must be at least 1"));
        }
        if self.frame_every == 0 || self.max_episode_steps == 0 || self.max_hold_steps == 0 {
            return Err(invalid(
                "collect.frame_every",
                "frame_every, max_episode_steps and max_hold_steps must be at least 1",
            ));
        }
        if self.envs == 0 || self.envs > 256 {
            return Err(invalid("collect.envs", "must be between 1 and 256"));
        }
        Ok(())
    }
}
