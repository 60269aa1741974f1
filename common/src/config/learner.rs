//! `[learner]`: the DQN and the Q-network's shape.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// Most hidden layers the Q-network may have (`learner.hidden`).
pub const MAX_HIDDEN_LAYERS: usize = 8;
/// Widest hidden layer the Q-network may have (`learner.hidden`).
pub const MAX_HIDDEN_WIDTH: usize = 4096;

/// `[learner]`: the DQN.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnerConfig {
    /// Widths of the Q-network's hidden layers, input side first (the paper's 100, 50, 25, 15,
    /// 8).
    pub hidden: Vec<usize>,
    /// The network also sees the previous action, one-hot after the latent (all zeros at an
    /// episode's first step): what `sim.steer_change_penalty` charges depends on it. Off in the
    /// paper. Needs one-step transitions (`actor.n_step = 1`).
    pub previous_action: bool,
    /// Transitions per update (the paper's 512).
    pub batch_size: usize,
    /// Discount factor γ (the paper's 0.999).
    pub gamma: f64,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// Copy the online network into the target network every this many updates (256).
    pub target_update_period: u64,
    /// Broadcast the weights to the actors every this many updates (256).
    pub weights_period: u64,
    /// Double DQN targets (off in the paper).
    pub double_dqn: bool,
    /// Huber instead of ½·td² loss (off in the paper).
    pub huber: bool,
    /// Where the Huber loss turns from quadratic to linear.
    pub huber_delta: f64,
    /// Clip each parameter's gradient to this L2 norm before Adam (0: off).
    pub max_grad_norm: f64,
    /// Save a checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// Sample requests kept in flight to the replay service.
    pub requests_in_flight: usize,
    /// Keep the replay table inside the learner's process instead of querying the service.
    pub colocated_replay: bool,
    /// CPU threads of the network backend (1 measured fastest for this MLP).
    pub threads: usize,
    /// CPU priority of the learner process as a `nice` value, 0 (normal) to 19: a flat-out
    /// learner on a machine it shares with actors takes at 10 only what CPU they leave.
    pub nice: u8,
    /// Seed of the weight initialization.
    pub seed: u64,
}

impl Default for LearnerConfig {
    /// `[learner]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().learner.clone()
    }
}

impl LearnerConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.hidden.len() > MAX_HIDDEN_LAYERS
            || self
                .hidden
                .iter()
                .any(|w| !(1..=MAX_HIDDEN_WIDTH).contains(w))
        {
            return Err(invalid(
                "learner.hidden",
                format!(
                    "must be at most {MAX_HIDDEN_LAYERS} widths, each between 1 and {MAX_HIDDEN_WIDTH}"
                ),
            ));
        }
        if self.batch_size == 0 || self.batch_size > 16384 {
            return Err(invalid("learner.batch_size", "must be between 1 and 16384"));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(invalid("learner.gamma", "must be in (0, 1]"));
        }
        if self.nice > 19 {
            return Err(invalid("learner.nice", "must be between 0 and 19"));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate < 1.0) {
            return Err(invalid("learner.learning_rate", "must be in (0, 1)"));
        }
        if !(self.huber_delta > 0.0 && self.huber_delta.is_finite()) {
            return Err(invalid(
                "learner.huber_delta",
                "must be positive and finite",
            ));
        }
        if !(self.max_grad_norm >= 0.0 && self.max_grad_norm.is_finite()) {
            return Err(invalid(
                "learner.max_grad_norm",
                "must be 0 (off) or positive",
            ));
        }
        if self.target_update_period == 0 || self.weights_period == 0 || self.checkpoint_every == 0
        {
            return Err(invalid(
                "learner.target_update_period",
                "target_update_period, weights_period and checkpoint_every must be at least 1",
            ));
        }
        if self.requests_in_flight == 0 || self.requests_in_flight > 64 {
            return Err(invalid(
                "learner.requests_in_flight",
                "must be between 1 and 64",
            ));
        }
        if self.threads == 0 || self.threads > 256 {
            return Err(invalid("learner.threads", "must be between 1 and 256"));
        }
        Ok(())
    }
}
