//! `[actor]`: environments, encoder and exploration.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// `[actor]`: environments, encoder and exploration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorConfig {
    /// Environments per actor process (stepped and rendered together).
    pub envs: usize,
    /// Groups the environments are split into: while the second group's cameras render, the
    /// first group's frames are encoded (1: one group, nothing overlapped).
    pub lanes: usize,
    /// Transitions per published message.
    pub publish_batch: usize,
    /// Messages held while no replay service is alive; beyond this the oldest are dropped
    /// (and counted in the actor's status).
    pub outbox_batches: usize,
    /// At least once (kept until acknowledged, resent, in order) or at most once.
    pub delivery: Delivery,
    /// At least once: most batches sent and not yet acknowledged as received.
    pub window_batches: usize,
    /// At least once: with batches unacknowledged and no acknowledgement for this long, ms,
    /// send again from the first one not received.
    pub resend_after_ms: u64,
    /// Model folder of the perception encoder.
    pub encoder: String,
    /// ε at the start (the paper's 0.9).
    pub epsilon_start: f64,
    /// ε at the end of the decay (the paper: below 0.05 after 10^5 steps).
    pub epsilon_end: f64,
    /// Environment steps, all actors together, over which ε falls linearly.
    pub epsilon_decay_steps: u64,
    /// Ape-X's constant per-actor ε_i = base^(1 + 7·i/(N−1)) instead of the decay.
    pub per_actor_epsilon: bool,
    /// Ape-X's base ε (0.4).
    pub per_actor_epsilon_base: f64,
    /// n of n-step returns (1: the paper's one-step targets).
    pub n_step: usize,
    /// Count-based novelty bonus β: a transition into a state whose latent hash was visited
    /// n times earns β/√n on top of its reward (0: off).
    pub novelty_bonus: f64,
    /// Bits of the SimHash of the latent that novelty counts visits of.
    pub novelty_bits: usize,
    /// Share of the training frames the actor makes dark, but for a lamp-lit patch, before it
    /// encodes them (perception's low-light augmentation; 0: off). Evaluation never changes
    /// frames.
    pub augment_dark: f64,
    /// Share of the training frames the actor crosses with bright slanted streaks (rain-like)
    /// before it encodes them (0: off).
    pub augment_streaks: f64,
    /// Seed of episodes and exploration; each actor mixes in its id.
    pub seed: u64,
}

/// How an actor's batches reach the replay service.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Delivery {
    /// Each batch is kept until the replay service acknowledges it as durable, resent after a
    /// timeout or a restart of the service, taken in order and never twice.
    AtLeastOnce,
    /// Each batch is sent once: one lost in a cut or an overflow is counted, not resent.
    AtMostOnce,
}

impl Default for ActorConfig {
    /// `[actor]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().actor.clone()
    }
}

impl ActorConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.envs == 0 || self.envs > 256 {
            return Err(invalid("actor.envs", "must be between 1 and 256"));
        }
        if !(1..=2).contains(&self.lanes) {
            return Err(invalid("actor.lanes", "must be 1 or 2"));
        }
        if self.publish_batch == 0 || self.publish_batch > 4096 {
            return Err(invalid("actor.publish_batch", "must be between 1 and 4096"));
        }
        if self.outbox_batches == 0 || self.outbox_batches > 1 << 20 {
            return Err(invalid(
                "actor.outbox_batches",
                "must be between 1 and 1048576",
            ));
        }
        for (key, v) in [
            ("actor.epsilon_start", self.epsilon_start),
            ("actor.epsilon_end", self.epsilon_end),
            ("actor.per_actor_epsilon_base", self.per_actor_epsilon_base),
            ("actor.augment_dark", self.augment_dark),
            ("actor.augment_streaks", self.augment_streaks),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(key, "must be in [0, 1]"));
            }
        }
        if self.window_batches == 0 || self.window_batches > self.outbox_batches {
            return Err(invalid(
                "actor.window_batches",
                format!(
                    "must be between 1 and actor.outbox_batches ({})",
                    self.outbox_batches
                ),
            ));
        }
        if !(10..=600_000).contains(&self.resend_after_ms) {
            return Err(invalid(
                "actor.resend_after_ms",
                "must be between 10 and 600000",
            ));
        }
        if self.n_step == 0 || self.n_step > 32 {
            return Err(invalid("actor.n_step", "must be between 1 and 32"));
        }
        if !(self.novelty_bonus >= 0.0 && self.novelty_bonus.is_finite()) {
            return Err(invalid(
                "actor.novelty_bonus",
                "must be 0 (off) or positive",
            ));
        }
        if self.novelty_bits == 0 || self.novelty_bits > 64 {
            return Err(invalid("actor.novelty_bits", "must be between 1 and 64"));
        }
        Ok(())
    }
}
