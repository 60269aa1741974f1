//! DQN (Mnih et al. 2015) as in the paper: an online and a target [`QNetwork`], Adam, and the
//! one-step (or n-step) TD loss, weighted by the importance-sampling weights of prioritized
//! replay. [`Dqn::update`] follows CleanRL's `dqn.py` top to bottom.
//!
//! A checkpoint folder holds `online.safetensors` (the policy crate's weights file),
//! `target.safetensors`, `optimizer.bin` (Adam's moments) and `dqn_state.json` (update count
//! and configuration), each written atomically (synced, renamed), the state file last: a folder
//! with a state file is complete.

use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::Bytes;
use latentdrive_common::Rng;
use latentdrive_common::config::{Config, ConfigError, LearnerConfig};
use latentdrive_common::transition::{SampledTransition, Transition};
use latentdrive_policy::folder::{WEIGHTS_FILE, write_atomic};
use latentdrive_policy::qnet::{MAX_ACTIONS, NetShape, QNetError, QNetwork, QPolicy};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The DQN's hyperparameters: the `[learner]` section of the configuration and the size of the
/// action set (`sim.actions`). It has no numbers of its own: [`DqnConfig::default`] is
/// [`Config::default`]'s, and it is checked by the configuration's one validation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DqnConfig {
    /// Size of the action set (3 in the paper; 5, 7 or 9 for finer steering).
    pub num_actions: usize,
    /// γ, the learning rate, target period, Double DQN, Huber loss and δ, clipping, seed.
    pub learner: LearnerConfig,
}

impl Default for DqnConfig {
    fn default() -> Self {
        DqnConfig::from_config(&Config::default())
    }
}

impl DqnConfig {
    /// The DQN of a configuration.
    pub fn from_config(cfg: &Config) -> DqnConfig {
        DqnConfig {
            num_actions: cfg.sim.actions.len(),
            learner: cfg.learner.clone(),
        }
    }

    /// The configuration's own checks of `[learner]`, and the action count the network allows.
    pub fn validate(&self) -> Result<(), DqnError> {
        if !(1..=MAX_ACTIONS).contains(&self.num_actions) {
            return Err(DqnError::Actions(self.num_actions));
        }
        self.learner.validate().map_err(DqnError::Config)?;
        self.shape().map(|_| ())
    }

    /// The Q-network's shape: `learner.hidden` widths, one output per action, the previous
    /// action in the input with `learner.previous_action`.
    pub fn shape(&self) -> Result<NetShape, DqnError> {
        NetShape::new(&self.learner.hidden, self.num_actions)
            .map(|shape| shape.with_previous_action(self.learner.previous_action))
            .map_err(|e| DqnError::Network(e.to_string()))
    }
}

/// DQN failures. File errors name the file.
#[derive(Debug, thiserror::Error)]
pub enum DqnError {
    /// A hyperparameter is out of range.
    #[error(transparent)]
    Config(ConfigError),
    /// The action count is outside what the network allows.
    #[error("invalid action count {0} (expected 1..={MAX_ACTIONS})")]
    Actions(usize),
    /// The network's shape is not one the Q-network allows.
    #[error("invalid Q-network: {0}")]
    Network(String),
    /// A batch that cannot be learned from (empty, an action out of range, a non-finite value).
    #[error("invalid batch: {0}")]
    Batch(String),
    /// Reading or writing a checkpoint file.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A checkpoint file with unusable content.
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
}

/// What one update measured (before its Adam step).
#[derive(Clone, Debug, PartialEq)]
pub struct UpdateStats {
    /// The loss minimized: mean over the batch of `weight · ½·td²` (or Huber).
    pub loss: f32,
    /// Mean of Q(s, a) over the batch.
    pub mean_q: f32,
    /// Largest Q(s, a) of the batch.
    pub max_q: f32,
    /// `|td|` of each item, in batch order, for priority updates.
    pub td_errors: Vec<f32>,
}

/// The largest value a discounted return can take when no step earns more than `max_reward`:
/// `max_reward / (1 − γ)` (infinite for γ = 1). A Q-network whose estimates rise above it has
/// diverged: bootstrapping feeds on its own overestimates (the paper's γ 0.999 allows 1 000).
pub fn q_value_bound(gamma: f64, max_reward: f64) -> f64 {
    if gamma >= 1.0 {
        f64::INFINITY
    } else {
        max_reward / (1.0 - gamma)
    }
}

/// How far above the bound max Q may go before [`DivergenceWatch`] calls it diverged: a policy
/// that earns nearly the largest reward every step has Q close to the bound, and function
/// approximation overestimates it a little (the study's `best` on the right turn, γ 0.99: max Q
/// 100.7 against 100). Divergence is a runaway (seven steering values: 9 400 against 1 000).
pub const DIVERGENCE_MARGIN: f64 = 0.1;

/// Watches the largest Q-value of each reporting window against [`q_value_bound`] and says
/// when it crosses the bound by more than [`DIVERGENCE_MARGIN`] and when it comes back under
/// that, once each way (so a diverging run logs one warning, not one per second).
#[derive(Clone, Debug, PartialEq)]
pub struct DivergenceWatch {
    bound: f64,
    above: bool,
}

/// What [`DivergenceWatch::observe`] saw change.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Divergence {
    /// Max Q rose above [`DivergenceWatch::limit`].
    Crossed,
    /// Max Q is back under [`DivergenceWatch::limit`].
    Recovered,
}

impl DivergenceWatch {
    pub fn new(bound: f64) -> Self {
        DivergenceWatch {
            bound,
            above: false,
        }
    }

    /// The bound it compares against.
    pub fn bound(&self) -> f64 {
        self.bound
    }

    /// The max Q above which it calls the Q-values diverged: the bound plus
    /// [`DIVERGENCE_MARGIN`] of it.
    pub fn limit(&self) -> f64 {
        self.bound * (1.0 + DIVERGENCE_MARGIN)
    }

    /// Whether the last observed max Q was above [`DivergenceWatch::limit`].
    pub fn above(&self) -> bool {
        self.above
    }

    /// Takes one window's max Q (a NaN counts as above: the network is lost either way).
    pub fn observe(&mut self, max_q: f64) -> Option<Divergence> {
        let above = max_q.is_nan() || max_q > self.limit();
        let change = match (self.above, above) {
            (false, true) => Some(Divergence::Crossed),
            (true, false) => Some(Divergence::Recovered),
            _ => None,
        };
        self.above = above;
        change
    }
}

/// The contents of `dqn_state.json`.
#[derive(Serialize, Deserialize)]
struct DqnState {
    format: String,
    updates: u64,
    /// Version 2: [`DqnConfig`]; version 1 held a flat list of hyperparameters, read only for
    /// its `num_actions`.
    config: serde_json::Value,
}

const STATE_FORMAT: &str = "latentdrive-dqn/2";
/// Checkpoints of the format before the hyperparameters became the configuration's.
const STATE_FORMAT_1: &str = "latentdrive-dqn/1";

/// A batch as tensors: what the online network learns from (`states`, `actions`, `weights`, on
/// the autodiff device) and what the target is computed from (`rewards`, `next_states`,
/// `discounts` = γ^n·(1 − done), on the plain device).
struct BatchTensors {
    states: Tensor<2>,
    actions: Tensor<2, Int>,
    weights: Tensor<1>,
    rewards: Tensor<1>,
    next_states: Tensor<2>,
    discounts: Tensor<1>,
}

/// The learner's DQN: online and target networks, Adam and the update count.
pub struct Dqn {
    cfg: DqnConfig,
    /// The networks' shape (`cfg.shape()`).
    shape: NetShape,
    /// Trained network, on the autodiff device.
    online: QNetwork,
    /// Frozen copy of `online` (plain device), refreshed every `target_update_period` updates.
    target: QNetwork,
    optimizer: ModuleOptimizer,
    device: Device,
    updates: u64,
}

impl Dqn {
    /// A fresh DQN: online weights drawn with `cfg.learner.seed`, the target a copy of them.
    pub fn new(cfg: DqnConfig) -> Result<Dqn, DqnError> {
        cfg.validate()?;
        let device = Device::default().autodiff();
        device.seed(cfg.learner.seed);
        let shape = cfg.shape()?;
        let online = QNetwork::new(&shape, &device);
        let target = online.valid();
        let optimizer = adam(&cfg);
        Ok(Dqn {
            cfg,
            shape,
            online,
            target,
            optimizer,
            device,
            updates: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DqnConfig {
        &self.cfg
    }

    /// The networks' shape (their input width among it).
    pub fn shape(&self) -> &NetShape {
        &self.shape
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// One Adam step on the TD loss of `batch`; refreshes the target network when the update
    /// count reaches a multiple of `target_update_period`.
    pub fn update(&mut self, batch: &[SampledTransition]) -> Result<UpdateStats, DqnError> {
        let b = self.tensors(batch)?;

        // TD targets, without gradient: y = r + γ^n · (1 − done) · max_a' Q_target(s', a').
        let td_target = self.td_target(&b).autodiff();

        // Q(s, a) of the online network and the weighted loss.
        let old_val = self
            .online
            .forward(b.states)
            .gather(1, b.actions)
            .squeeze_dim::<1>(1);
        let td = td_target - old_val.clone();
        let per_item = if self.cfg.learner.huber {
            huber(td.clone(), self.cfg.learner.huber_delta)
        } else {
            td.clone().square().mul_scalar(0.5)
        };
        let loss = (per_item * b.weights).mean();
        let stats = stats(&loss, old_val, td);

        // Optimize the model.
        let grads = GradientsParams::from_grads(loss.backward(), &self.online);
        self.online =
            self.optimizer
                .step(self.cfg.learner.learning_rate, self.online.clone(), grads);

        // Update the target network.
        self.updates += 1;
        if self
            .updates
            .is_multiple_of(self.cfg.learner.target_update_period)
        {
            self.target = self.online.valid();
        }
        Ok(stats)
    }

    /// `y = r + discount · V_target(s')`, V being the target network's max over actions, or with
    /// Double DQN its value of the online network's greedy action.
    fn td_target(&self, b: &BatchTensors) -> Tensor<1> {
        let target_q = self.target.forward(b.next_states.clone());
        let next_value = if self.cfg.learner.double_dqn {
            let greedy = self.online.valid().forward(b.next_states.clone()).argmax(1);
            target_q.gather(1, greedy)
        } else {
            target_q.max_dim(1)
        };
        b.rewards.clone() + b.discounts.clone() * next_value.squeeze_dim::<1>(1)
    }

    /// The TD targets `y_i` that [`update`](Self::update) would regress `batch` onto now.
    pub fn td_targets(&self, batch: &[SampledTransition]) -> Result<Vec<f32>, DqnError> {
        let b = self.tensors(batch)?;
        Ok(to_vec(self.td_target(&b)))
    }

    /// Checks a batch and turns it into tensors.
    fn tensors(&self, batch: &[SampledTransition]) -> Result<BatchTensors, DqnError> {
        if batch.is_empty() {
            return Err(DqnError::Batch("empty".into()));
        }
        let (n, width) = (batch.len(), self.shape.input_width());
        let mut states = Vec::with_capacity(n * width);
        let mut next_states = Vec::with_capacity(n * width);
        let mut actions = Vec::with_capacity(n);
        let mut weights = Vec::with_capacity(n);
        let mut rewards = Vec::with_capacity(n);
        let mut discounts = Vec::with_capacity(n);
        for (i, item) in batch.iter().enumerate() {
            let t = &item.transition;
            if t.action as usize >= self.cfg.num_actions {
                return Err(DqnError::Batch(format!(
                    "item {i}: action {} of {} actions",
                    t.action, self.cfg.num_actions
                )));
            }
            if !t.is_finite() {
                return Err(DqnError::Batch(format!("item {i}: non-finite value")));
            }
            if !(item.weight.is_finite() && item.weight >= 0.0) {
                return Err(DqnError::Batch(format!(
                    "item {i}: importance weight {}",
                    item.weight
                )));
            }
            if t.prev_action
                .is_some_and(|a| a as usize >= self.cfg.num_actions)
            {
                return Err(DqnError::Batch(format!(
                    "item {i}: previous action {:?} of {} actions",
                    t.prev_action, self.cfg.num_actions
                )));
            }
            // One-step transitions (the configuration refuses n-step ones with the previous
            // action): the action before `next_state` is `action`.
            self.shape.push_input(&mut states, &t.state, t.prev_action);
            self.shape
                .push_input(&mut next_states, &t.next_state, Some(t.action));
            actions.push(t.action as i64);
            weights.push(item.weight);
            rewards.push(t.reward);
            discounts.push(if t.done {
                0.0
            } else {
                self.cfg.learner.gamma.powi(t.bootstrap_steps as i32) as f32
            });
        }
        let plain = self.device.clone().inner();
        let ad = &self.device;
        Ok(BatchTensors {
            states: Tensor::from_data(TensorData::new(states, [n, width]), ad),
            actions: Tensor::from_data(TensorData::new(actions, [n, 1]), ad),
            weights: Tensor::from_data(TensorData::new(weights, [n]), ad),
            rewards: Tensor::from_data(TensorData::new(rewards, [n]), &plain),
            next_states: Tensor::from_data(TensorData::new(next_states, [n, width]), &plain),
            discounts: Tensor::from_data(TensorData::new(discounts, [n]), &plain),
        })
    }

    /// The online weights as a safetensors file, for weight broadcasts.
    pub fn online_bytes(&self) -> Vec<u8> {
        self.online.to_bytes()
    }

    /// The target weights as a safetensors file.
    pub fn target_bytes(&self) -> Vec<u8> {
        self.target.to_bytes()
    }

    /// An inference copy of the online network.
    pub fn policy(&self) -> QPolicy {
        QPolicy::new(&self.online)
    }

    /// Online Q-values of `batch` input rows (row-major in and out; [`Dqn::shape`]'s
    /// `push_input` builds them), for diagnostics.
    ///
    /// # Panics
    ///
    /// If `latents.len() != batch * input_width`.
    pub fn q_values(&self, latents: &[f32], batch: usize) -> Vec<f32> {
        self.policy().q_values(latents, batch)
    }

    /// Target-network Q-values of `batch` input rows (row-major in and out), for diagnostics.
    ///
    /// # Panics
    ///
    /// If `latents.len() != batch * input_width`.
    pub fn target_q_values(&self, latents: &[f32], batch: usize) -> Vec<f32> {
        QPolicy::new(&self.target).q_values(latents, batch)
    }

    /// Writes a checkpoint into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<(), DqnError> {
        std::fs::create_dir_all(dir).map_err(|source| DqnError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        write_file(&dir.join(ONLINE_FILE), &self.online.to_bytes())?;
        write_file(&dir.join(TARGET_FILE), &self.target.to_bytes())?;
        let optimizer_path = dir.join(OPTIMIZER_FILE);
        let optimizer = self.optimizer.into_bytes().map_err(|e| DqnError::File {
            path: optimizer_path.clone(),
            reason: format!("cannot serialize the optimizer state: {e}"),
        })?;
        write_file(&optimizer_path, &optimizer)?;
        // Written last: its presence says the checkpoint is complete.
        let state = serde_json::to_value(&self.cfg).and_then(|config| {
            serde_json::to_string_pretty(&DqnState {
                format: STATE_FORMAT.into(),
                updates: self.updates,
                config,
            })
        });
        let text = state.map_err(|e| DqnError::File {
            path: dir.join(STATE_FILE),
            reason: e.to_string(),
        })?;
        write_file(&dir.join(STATE_FILE), text.as_bytes())
    }

    /// Restores a checkpoint written by [`save`](Self::save): weights, Adam state and update
    /// count. The checkpoint's action count must equal `cfg.num_actions`; the other
    /// hyperparameters are taken from `cfg` (so a resumed run may change them).
    pub fn load(dir: &Path, cfg: DqnConfig) -> Result<Dqn, DqnError> {
        cfg.validate()?;
        let state_path = dir.join(STATE_FILE);
        let text = read(&state_path)?;
        let state: DqnState = serde_json::from_slice(&text).map_err(|e| DqnError::File {
            path: state_path.clone(),
            reason: format!("invalid state: {e}"),
        })?;
        if state.format != STATE_FORMAT && state.format != STATE_FORMAT_1 {
            return Err(DqnError::File {
                path: state_path,
                reason: format!("format `{}`, expected `{STATE_FORMAT}`", state.format),
            });
        }
        let saved_actions = state.config.get("num_actions").and_then(|n| n.as_u64());
        if saved_actions != Some(cfg.num_actions as u64) {
            return Err(DqnError::File {
                path: state_path,
                reason: format!(
                    "the checkpoint has {} actions, the configuration {}",
                    saved_actions.map_or("no count of".to_string(), |n| n.to_string()),
                    cfg.num_actions
                ),
            });
        }
        if serde_json::to_value(&cfg).ok().as_ref() != Some(&state.config) {
            tracing::info!(saved = %state.config, now = ?cfg, "DQN hyperparameters changed");
        }
        let device = Device::default().autodiff();
        let plain = device.clone().inner();
        let shape = cfg.shape()?;
        let online = load_net(&dir.join(ONLINE_FILE), &shape, &device)?;
        let target = load_net(&dir.join(TARGET_FILE), &shape, &plain)?.valid();
        let optimizer_path = dir.join(OPTIMIZER_FILE);
        let bytes = read(&optimizer_path)?;
        let optimizer = load_optimizer(&cfg, bytes).map_err(|reason| DqnError::File {
            path: optimizer_path,
            reason,
        })?;
        Ok(Dqn {
            cfg,
            shape,
            online,
            target,
            optimizer,
            device,
            updates: state.updates,
        })
    }
}

/// File names inside a checkpoint folder: the online network is the policy's weights file.
pub const ONLINE_FILE: &str = WEIGHTS_FILE;
/// See [`ONLINE_FILE`].
pub const TARGET_FILE: &str = "target.safetensors";
/// See [`ONLINE_FILE`].
pub const OPTIMIZER_FILE: &str = "optimizer.bin";
/// See [`ONLINE_FILE`].
pub const STATE_FILE: &str = "dqn_state.json";

/// Huber loss of each TD error: ½·td² where |td| ≤ δ, δ·(|td| − ½·δ) beyond.
fn huber(td: Tensor<1>, delta: f64) -> Tensor<1> {
    let abs = td.abs();
    let quadratic = abs.clone().clamp_max(delta);
    let linear = abs - quadratic.clone();
    quadratic.square().mul_scalar(0.5) + linear.mul_scalar(delta)
}

/// The statistics of an update from its loss, Q(s, a) and TD errors.
fn stats(loss: &Tensor<1>, q: Tensor<1>, td: Tensor<1>) -> UpdateStats {
    let q = to_vec(q);
    let td_errors = to_vec(td).into_iter().map(f32::abs).collect();
    UpdateStats {
        loss: loss.clone().into_scalar::<f32>(),
        mean_q: q.iter().sum::<f32>() / q.len().max(1) as f32,
        max_q: q.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        td_errors,
    }
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("float tensors hold f32")
}

fn read(path: &Path) -> Result<Vec<u8>, DqnError> {
    std::fs::read(path).map_err(|source| DqnError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn load_net(path: &Path, shape: &NetShape, device: &Device) -> Result<QNetwork, DqnError> {
    let bytes = read(path)?;
    QNetwork::from_bytes(&bytes, shape, device).map_err(|e: QNetError| DqnError::File {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The configured Adam (with gradient clipping when `max_grad_norm` is set).
fn adam(cfg: &DqnConfig) -> ModuleOptimizer {
    let norm = cfg.learner.max_grad_norm;
    let clip = (norm > 0.0).then_some(burn::grad_clipping::GradientClippingConfig::Norm(
        norm as f32,
    ));
    AdamConfig::new().with_grad_clipping(clip).init()
}

/// Adam from its serialized state. burn panics on some malformed records (a tensor without a
/// parameter id) rather than returning an error; that panic is turned into an error here.
fn load_optimizer(cfg: &DqnConfig, bytes: Vec<u8>) -> Result<ModuleOptimizer, String> {
    let fresh = adam(cfg);
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
        fresh
            .from_bytes(Bytes::from_bytes_vec(bytes))
            .map_err(|e| format!("invalid optimizer state: {e}"))
    }))
    .unwrap_or_else(|_| Err("invalid optimizer state".into()))
}

/// Writes a file atomically (the policy crate's [`write_atomic`]: synced, renamed).
fn write_file(path: &Path, bytes: &[u8]) -> Result<(), DqnError> {
    write_atomic(path, bytes).map_err(|source| DqnError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// `n` random transitions with finite values (latents and rewards uniform in [−1, 1], 5 %
/// terminal, uniform weights), for benchmarks and tests.
pub fn random_batch(n: usize, num_actions: usize, seed: u64) -> Vec<SampledTransition> {
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|i| {
            let mut t = Transition::zeroed();
            for x in t.state.iter_mut().chain(t.next_state.iter_mut()) {
                *x = rng.range(-1.0, 1.0) as f32;
            }
            t.action = rng.below(num_actions.clamp(1, MAX_ACTIONS) as u64) as u8;
            t.reward = rng.range(-1.0, 1.0) as f32;
            t.done = rng.chance(0.05);
            SampledTransition {
                key: i as u64,
                probability: 1.0 / n as f64,
                weight: 1.0,
                transition: t,
            }
        })
        .collect()
}

/// Updates per second of a DQN at `batch` (random transitions), timed over at least `seconds`
/// after three warm-up updates (at least one timed update). Runs on whatever rayon pool the
/// process has: set its size before calling.
pub fn bench_updates(cfg: &DqnConfig, batch: usize, seconds: f64) -> f64 {
    let cfg = cfg.clone();
    let mut dqn = Dqn::new(cfg.clone()).expect("the default configuration is valid");
    let data = random_batch(batch.max(1), cfg.num_actions, 1);
    for _ in 0..3 {
        dqn.update(&data).expect("random batches are valid");
    }
    let start = Instant::now();
    let mut n = 0u64;
    while n == 0 || start.elapsed().as_secs_f64() < seconds {
        dqn.update(&data).expect("random batches are valid");
        n += 1;
    }
    n as f64 / start.elapsed().as_secs_f64()
}
