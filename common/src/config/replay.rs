//! `[replay]`: the replay table.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// `[replay]`: the replay table (Reverb semantics).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    /// Transitions held; the oldest is removed first (the paper's 7500).
    pub capacity: usize,
    /// Transitions before the first sample (CleanRL's learning_starts).
    pub min_size: usize,
    /// Sampled transitions per inserted one: 512 keeps the paper's pace of one update of 512
    /// per environment step (all actors together). 0 switches the rate limiter off.
    pub samples_per_insert: f64,
    /// The flat-out mode, `[min, max]` (empty: off): instead of holding `samples_per_insert`,
    /// the learner samples as fast as it can and the actors insert as fast as they can while
    /// the samples per insert stay between `min` and `max` over a window of `rate_tolerance`
    /// inserts; `samples_per_insert` is then unused.
    pub samples_per_insert_bounds: Vec<f64>,
    /// How many inserts the learner may lead or lag that pace by (the bounds' window).
    pub rate_tolerance: f64,
    /// Prioritized replay (sum tree) instead of uniform sampling.
    pub prioritized: bool,
    /// Prioritization exponent α.
    pub alpha: f64,
    /// Importance-sampling exponent β at the start; it anneals linearly to 1.
    pub beta_start: f64,
    /// Sampled batches over which β reaches 1 (0: 1 at once).
    pub beta_steps: u64,
    /// Added to every updated priority, so that no transition becomes impossible to draw.
    pub priority_epsilon: f64,
    /// Snapshot the table to the run folder this often, seconds (a write-ahead log covers
    /// the time between).
    pub snapshot_every_s: f64,
    /// Seed of the sampling.
    pub seed: u64,
}

impl Default for ReplayConfig {
    /// `[replay]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().replay.clone()
    }
}

impl ReplayConfig {
    /// The most samples per insert the rate limiter allows: `samples_per_insert`, or the upper
    /// bound in the flat-out mode (0: off).
    pub fn max_samples_per_insert(&self) -> f64 {
        match self.samples_per_insert_bounds[..] {
            [_, max] => max,
            _ => self.samples_per_insert,
        }
    }

    /// The flat-out mode's `(min, max)`, when it is on.
    pub fn flat_out(&self) -> Option<(f64, f64)> {
        match self.samples_per_insert_bounds[..] {
            [min, max] => Some((min, max)),
            _ => None,
        }
    }
}

/// The largest replay capacity (about 9 GB of transitions).
pub const MAX_CAPACITY: usize = 1 << 24;

impl ReplayConfig {
    /// The checks that keep the table sound: a capacity in `1..=MAX_CAPACITY`, a minimum size
    /// within it, `alpha` and `beta_start` in `[0, 1]`, a positive `priority_epsilon`, a
    /// non-negative ratio and a tolerance of at least one insert (with less, inserts and
    /// samples block each other once the minimum size is reached).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=MAX_CAPACITY).contains(&self.capacity) {
            return Err(invalid(
                "replay.capacity",
                format!("must be between 1 and {MAX_CAPACITY}"),
            ));
        }
        if self.min_size == 0 || self.min_size > self.capacity {
            return Err(invalid(
                "replay.min_size",
                "must be between 1 and the capacity",
            ));
        }
        if !(self.samples_per_insert >= 0.0 && self.samples_per_insert.is_finite()) {
            return Err(invalid(
                "replay.samples_per_insert",
                "must be 0 (off) or positive",
            ));
        }
        match self.samples_per_insert_bounds[..] {
            [] => {}
            [min, max] if min >= 0.0 && min <= max && max > 0.0 && max.is_finite() => {}
            _ => {
                return Err(invalid(
                    "replay.samples_per_insert_bounds",
                    "must be empty (off) or [min, max] with 0 <= min <= max and max > 0, \
                     e.g. [32.0, 512.0]",
                ));
            }
        }
        if !(self.rate_tolerance >= 1.0 && self.rate_tolerance.is_finite()) {
            return Err(invalid("replay.rate_tolerance", "must be at least 1"));
        }
        if !(0.0..=1.0).contains(&self.alpha) {
            return Err(invalid("replay.alpha", "must be in [0, 1]"));
        }
        if !(0.0..=1.0).contains(&self.beta_start) {
            return Err(invalid("replay.beta_start", "must be in [0, 1]"));
        }
        if !(self.priority_epsilon > 0.0 && self.priority_epsilon.is_finite()) {
            return Err(invalid(
                "replay.priority_epsilon",
                "must be positive and finite",
            ));
        }
        if self.snapshot_every_s.is_nan() || self.snapshot_every_s <= 0.0 {
            return Err(invalid("replay.snapshot_every_s", "must be positive"));
        }
        Ok(())
    }
}
