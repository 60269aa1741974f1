//! The data model shared by actors, the replay service and the learner.

/// Size of the latent state (the encoder's output).
pub const LATENT_DIM: usize = 64;

/// A latent state.
pub type Latent = [f32; LATENT_DIM];

/// The largest reward one environment step can give: the paper's `R = 1` for a car wholly in
/// its own lane (the barrier-aware reward and the shaping terms only take from it). With the
/// novelty bonus `β` a step can earn up to `1 + β`.
pub const MAX_STEP_REWARD: f32 = 1.0;

/// One step of experience. With n-step returns, `reward` is the discounted sum of `n` rewards
/// and the learner bootstraps with `gamma^bootstrap_steps`.
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    pub state: Latent,
    /// Index into the action set.
    pub action: u8,
    /// The action taken just before `state` (`None` at an episode's first step). The
    /// previous action of `next_state` is `action` (previous-action inputs need one-step
    /// transitions, `actor.n_step = 1`).
    pub prev_action: Option<u8>,
    pub reward: f32,
    pub next_state: Latent,
    /// The episode terminated at `next_state` (crash or off-road): no bootstrap. A truncation by
    /// the step limit is not `done`.
    pub done: bool,
    /// Steps between `state` and `next_state` (1 for one-step returns).
    pub bootstrap_steps: u8,
    /// Actor that produced it.
    pub actor: u32,
    /// Episode number within that actor.
    pub episode: u64,
    /// Step of `state` within its episode.
    pub step: u32,
    /// Version of the weights that chose `action`.
    pub policy_version: u64,
}

impl Transition {
    /// A transition with every field zero (tests and buffers).
    pub fn zeroed() -> Self {
        Transition {
            state: [0.0; LATENT_DIM],
            action: 0,
            prev_action: None,
            reward: 0.0,
            next_state: [0.0; LATENT_DIM],
            done: false,
            bootstrap_steps: 1,
            actor: 0,
            episode: 0,
            step: 0,
            policy_version: 0,
        }
    }

    /// Whether every float is finite.
    pub fn is_finite(&self) -> bool {
        self.reward.is_finite()
            && self.state.iter().all(|x| x.is_finite())
            && self.next_state.iter().all(|x| x.is_finite())
    }
}

/// A transition drawn from the replay table, with what prioritized replay needs.
#[derive(Clone, Debug, PartialEq)]
pub struct SampledTransition {
    /// The table's key of the item (for priority updates).
    pub key: u64,
    /// Probability with which it was drawn (uniform: 1/size).
    pub probability: f64,
    /// Importance-sampling weight, normalized so the largest in the batch is 1 (uniform: 1).
    pub weight: f32,
    pub transition: Transition,
}
