//! DQN (Mnih et al. 2015) as in the paper: an online and a target [`QNetwork`], Adam, and the
//! one-step (or n-step) TD loss, weighted by the importance-sampling weights of prioritized
//! replay. [`Dqn::update`] follows CleanRL's `dqn.py` top to bottom.
//!
//! A checkpoint folder holds `online.safetensors`, `target.safetensors`, `optimizer.bin` (Adam's
//! moments) and `dqn_state.json` (update count and configuration), each written through a
//! temporary file and a rename, the state file last: a folder with a state file is complete.

use crate::qnet::{MAX_ACTIONS, QNetError, QNetwork, QPolicy};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::Bytes;
use latentdrive_common::Rng;
use latentdrive_common::transition::{LATENT_DIM, SampledTransition, Transition};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Hyperparameters of the DQN.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DqnConfig {
    /// Size of the action set (3 in the paper; 5, 7 or 9 for finer steering).
    pub num_actions: usize,
    /// Discount factor γ.
    pub gamma: f64,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// The target network is refreshed after every this many updates.
    pub target_update_period: u64,
    /// Double DQN targets: the online network picks the next action, the target network
    /// values it.
    pub double_dqn: bool,
    /// Huber loss instead of ½·td².
    pub huber: bool,
    /// Where the Huber loss turns from quadratic to linear.
    pub huber_delta: f64,
    /// Seed of the weight initialization.
    pub seed: u64,
    /// Clip each parameter's gradient to this L2 norm before Adam (0: no clipping).
    pub max_grad_norm: f64,
}

impl Default for DqnConfig {
    fn default() -> Self {
        DqnConfig {
            num_actions: 3,
            gamma: 0.999,
            learning_rate: 1e-3,
            target_update_period: 256,
            double_dqn: false,
            huber: false,
            huber_delta: 1.0,
            seed: 0,
            max_grad_norm: 0.0,
        }
    }
}

impl DqnConfig {
    /// Checks the ranges of the hyperparameters.
    pub fn validate(&self) -> Result<(), DqnError> {
        let bad = |what: &str| Err(DqnError::Config(what.to_string()));
        if !(1..=MAX_ACTIONS).contains(&self.num_actions) {
            return bad(&format!(
                "num_actions = {} is outside 1..={MAX_ACTIONS}",
                self.num_actions
            ));
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad(&format!("gamma = {} is outside [0, 1]", self.gamma));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return bad(&format!(
                "learning_rate = {} must be positive",
                self.learning_rate
            ));
        }
        if self.target_update_period == 0 {
            return bad("target_update_period must be at least 1");
        }
        if !(self.huber_delta > 0.0 && self.huber_delta.is_finite()) {
            return bad(&format!(
                "huber_delta = {} must be positive",
                self.huber_delta
            ));
        }
        Ok(())
    }
}

/// DQN failures. File errors name the file.
#[derive(Debug, thiserror::Error)]
pub enum DqnError {
    /// A hyperparameter is out of range.
    #[error("invalid DQN configuration: {0}")]
    Config(String),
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
    config: DqnConfig,
}

const STATE_FORMAT: &str = "latentdrive-dqn/1";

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
    /// Trained network, on the autodiff device.
    online: QNetwork,
    /// Frozen copy of `online` (plain device), refreshed every `target_update_period` updates.
    target: QNetwork,
    optimizer: ModuleOptimizer,
    device: Device,
    updates: u64,
}

impl Dqn {
    /// A fresh DQN: online weights drawn with `cfg.seed`, the target a copy of them.
    pub fn new(cfg: DqnConfig) -> Result<Dqn, DqnError> {
        cfg.validate()?;
        let device = Device::default().autodiff();
        device.seed(cfg.seed);
        let online = QNetwork::new(cfg.num_actions, &device);
        let target = online.valid();
        let optimizer = adam(&cfg);
        Ok(Dqn {
            cfg,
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
        let per_item = if self.cfg.huber {
            huber(td.clone(), self.cfg.huber_delta)
        } else {
            td.clone().square().mul_scalar(0.5)
        };
        let loss = (per_item * b.weights).mean();
        let stats = stats(&loss, old_val, td);

        // Optimize the model.
        let grads = GradientsParams::from_grads(loss.backward(), &self.online);
        self.online = self
            .optimizer
            .step(self.cfg.learning_rate, self.online.clone(), grads);

        // Update the target network.
        self.updates += 1;
        if self.updates.is_multiple_of(self.cfg.target_update_period) {
            self.target = self.online.valid();
        }
        Ok(stats)
    }

    /// `y = r + discount · V_target(s')`, V being the target network's max over actions, or with
    /// Double DQN its value of the online network's greedy action.
    fn td_target(&self, b: &BatchTensors) -> Tensor<1> {
        let target_q = self.target.forward(b.next_states.clone());
        let next_value = if self.cfg.double_dqn {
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
        let n = batch.len();
        let mut states = Vec::with_capacity(n * LATENT_DIM);
        let mut next_states = Vec::with_capacity(n * LATENT_DIM);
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
            states.extend_from_slice(&t.state);
            next_states.extend_from_slice(&t.next_state);
            actions.push(t.action as i64);
            weights.push(item.weight);
            rewards.push(t.reward);
            discounts.push(if t.done {
                0.0
            } else {
                self.cfg.gamma.powi(t.bootstrap_steps as i32) as f32
            });
        }
        let plain = self.device.clone().inner();
        let ad = &self.device;
        Ok(BatchTensors {
            states: Tensor::from_data(TensorData::new(states, [n, LATENT_DIM]), ad),
            actions: Tensor::from_data(TensorData::new(actions, [n, 1]), ad),
            weights: Tensor::from_data(TensorData::new(weights, [n]), ad),
            rewards: Tensor::from_data(TensorData::new(rewards, [n]), &plain),
            next_states: Tensor::from_data(TensorData::new(next_states, [n, LATENT_DIM]), &plain),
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

    /// Online Q-values of `batch` latents (row-major in and out), for diagnostics.
    ///
    /// # Panics
    ///
    /// If `latents.len() != batch * 64`.
    pub fn q_values(&self, latents: &[f32], batch: usize) -> Vec<f32> {
        self.policy().q_values(latents, batch)
    }

    /// Target-network Q-values of `batch` latents (row-major in and out), for diagnostics.
    ///
    /// # Panics
    ///
    /// If `latents.len() != batch * 64`.
    pub fn target_q_values(&self, latents: &[f32], batch: usize) -> Vec<f32> {
        QPolicy::new(&self.target).q_values(latents, batch)
    }

    /// Writes a checkpoint into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<(), DqnError> {
        std::fs::create_dir_all(dir).map_err(|source| DqnError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        write_atomic(&dir.join(ONLINE_FILE), &self.online.to_bytes())?;
        write_atomic(&dir.join(TARGET_FILE), &self.target.to_bytes())?;
        let optimizer_path = dir.join(OPTIMIZER_FILE);
        let optimizer = self.optimizer.into_bytes().map_err(|e| DqnError::File {
            path: optimizer_path.clone(),
            reason: format!("cannot serialize the optimizer state: {e}"),
        })?;
        write_atomic(&optimizer_path, &optimizer)?;
        // Written last: its presence says the checkpoint is complete.
        let state = DqnState {
            format: STATE_FORMAT.into(),
            updates: self.updates,
            config: self.cfg.clone(),
        };
        let text = serde_json::to_string_pretty(&state).map_err(|e| DqnError::File {
            path: dir.join(STATE_FILE),
            reason: e.to_string(),
        })?;
        write_atomic(&dir.join(STATE_FILE), text.as_bytes())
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
        if state.format != STATE_FORMAT {
            return Err(DqnError::File {
                path: state_path,
                reason: format!("format `{}`, expected `{STATE_FORMAT}`", state.format),
            });
        }
        if state.config.num_actions != cfg.num_actions {
            return Err(DqnError::File {
                path: state_path,
                reason: format!(
                    "the checkpoint has {} actions, the configuration {}",
                    state.config.num_actions, cfg.num_actions
                ),
            });
        }
        if state.config != cfg {
            tracing::info!(saved = ?state.config, now = ?cfg, "DQN hyperparameters changed");
        }
        let device = Device::default().autodiff();
        let plain = device.clone().inner();
        let online = load_net(&dir.join(ONLINE_FILE), cfg.num_actions, &device)?;
        let target = load_net(&dir.join(TARGET_FILE), cfg.num_actions, &plain)?.valid();
        let optimizer_path = dir.join(OPTIMIZER_FILE);
        let bytes = read(&optimizer_path)?;
        let optimizer = load_optimizer(&cfg, bytes).map_err(|reason| DqnError::File {
            path: optimizer_path,
            reason,
        })?;
        Ok(Dqn {
            cfg,
            online,
            target,
            optimizer,
            device,
            updates: state.updates,
        })
    }
}

/// File names inside a checkpoint folder.
pub const ONLINE_FILE: &str = "online.safetensors";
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

fn load_net(path: &Path, num_actions: usize, device: &Device) -> Result<QNetwork, DqnError> {
    let bytes = read(path)?;
    QNetwork::from_bytes(&bytes, num_actions, device).map_err(|e: QNetError| DqnError::File {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The configured Adam (with gradient clipping when `max_grad_norm` is set).
fn adam(cfg: &DqnConfig) -> ModuleOptimizer {
    let clip = (cfg.max_grad_norm > 0.0).then_some(
        burn::grad_clipping::GradientClippingConfig::Norm(cfg.max_grad_norm as f32),
    );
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

/// Writes a file through a temporary one and a rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DqnError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let io = |source| DqnError::Io {
        path: path.to_path_buf(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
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

/// Updates per second of the default DQN at `batch` (random transitions), timed over at least
/// `seconds` after three warm-up updates (at least one timed update). Runs on whatever rayon
/// pool the process has: set its size before calling.
pub fn bench_updates(batch: usize, seconds: f64) -> f64 {
    let cfg = DqnConfig::default();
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
