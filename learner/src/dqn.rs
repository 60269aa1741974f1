//! DQN (Mnih et al. 2015) as in the paper: an online and a target Q-network, Adam, and the
//! one-step (or n-step) TD loss, weighted by the importance-sampling weights of prioritized
//! replay. [`Dqn::update`] follows CleanRL's `dqn.py` top to bottom; the arithmetic under it
//! (forward, backward, clipping, Adam) is [`crate::mlp`]'s.
//!
//! A checkpoint folder holds `online.safetensors` (the policy crate's weights file),
//! `target.safetensors`, `optimizer.bin` (Adam's moments, a safetensors file) and
//! `dqn_state.json` (update count and configuration), each written atomically (synced,
//! renamed), the state file last: a folder with a state file is complete.

use crate::mlp::{Adam, Grads, Net, Par, Pass};
use latentdrive_common::Rng;
use latentdrive_common::config::{Config, ConfigError, LearnerConfig};
use latentdrive_common::transition::{SampledTransition, Transition};
use latentdrive_policy::folder::{WEIGHTS_FILE, write_atomic};
use latentdrive_policy::qnet::{MAX_ACTIONS, MIN_ACTIONS, NetShape, QNetError, QPolicy, argmax};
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
        if !(MIN_ACTIONS..=MAX_ACTIONS).contains(&self.num_actions) {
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
    #[error("invalid action count {0} (expected {MIN_ACTIONS}..={MAX_ACTIONS})")]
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

/// Version 3: the learner's own Adam state in `optimizer.bin` ([`OPTIMIZER_FORMAT`]); versions
/// 1 and 2 were written by the burn learner, whose optimizer record is not read (a resumed run
/// starts Adam's moments afresh, with a warning).
const STATE_FORMAT: &str = "latentdrive-dqn/3";
/// Checkpoints of the burn learner.
const STATE_FORMAT_2: &str = "latentdrive-dqn/2";
/// Checkpoints of the format before the hyperparameters became the configuration's.
const STATE_FORMAT_1: &str = "latentdrive-dqn/1";
/// `optimizer.bin`: a safetensors file of Adam's moments (`m.layers.{i}.weight`, …, `v.…`) with
/// this format and the step count in its metadata.
const OPTIMIZER_FORMAT: &str = "latentdrive-adam/1";

/// The buffers of one update, kept between updates so that an update allocates nothing.
#[derive(Default)]
struct Workspace {
    /// Inputs (`rows × input_width`) and per-item values of the batch.
    states: Vec<f32>,
    next_states: Vec<f32>,
    actions: Vec<usize>,
    weights: Vec<f32>,
    rewards: Vec<f32>,
    discounts: Vec<f32>,
    /// TD targets.
    targets: Vec<f32>,
    /// Each layer's output: the online network on `states` (kept for the backward pass), the
    /// target network on `next_states`, the online network on `next_states` (Double DQN).
    online: Vec<Vec<f32>>,
    target: Vec<Vec<f32>>,
    greedy: Vec<Vec<f32>>,
    /// Gradients with respect to a layer's output, and their scratch.
    d_out: Vec<f32>,
    d_hidden: Vec<f32>,
    grads: Option<Grads>,
}

impl Workspace {
    fn for_net(net: &Net) -> Workspace {
        let layers = net.layers.len();
        Workspace {
            online: vec![Vec::new(); layers],
            target: vec![Vec::new(); layers],
            greedy: vec![Vec::new(); layers],
            grads: Some(Grads::zeros(net)),
            ..Workspace::default()
        }
    }
}

/// The learner's DQN: online and target networks, Adam and the update count.
pub struct Dqn {
    cfg: DqnConfig,
    /// The networks' shape (`cfg.shape()`).
    shape: NetShape,
    /// The trained network.
    online: Net,
    /// Frozen copy of `online`, refreshed every `target_update_period` updates.
    target: Net,
    adam: Adam,
    updates: u64,
    par: Par,
    work: Workspace,
}

impl Dqn {
    /// A fresh DQN: online weights drawn with `cfg.learner.seed`, the target a copy of them.
    pub fn new(cfg: DqnConfig) -> Result<Dqn, DqnError> {
        cfg.validate()?;
        let shape = cfg.shape()?;
        let online = Net::init(&shape, cfg.learner.seed);
        let adam = Adam::new(&online);
        Ok(Dqn::assemble(cfg, shape, online.clone(), online, adam, 0))
    }

    fn assemble(
        cfg: DqnConfig,
        shape: NetShape,
        online: Net,
        target: Net,
        adam: Adam,
        updates: u64,
    ) -> Dqn {
        Dqn {
            par: Par(cfg.learner.threads),
            work: Workspace::for_net(&online),
            cfg,
            shape,
            online,
            target,
            adam,
            updates,
        }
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
        let mut w = std::mem::take(&mut self.work);
        let result = self.update_with(batch, &mut w);
        self.work = w;
        result
    }

    fn update_with(
        &mut self,
        batch: &[SampledTransition],
        w: &mut Workspace,
    ) -> Result<UpdateStats, DqnError> {
        let n = self.fill(batch, w)?;

        // TD targets, without gradient: y = r + γ^n · (1 − done) · max_a' Q_target(s', a').
        self.td_target(n, w);

        // Q(s, a) of the online network, the TD errors and the weighted loss.
        self.online.forward(&w.states, n, &mut w.online, self.par);
        let q_all = w.online.last().expect("a network has layers");
        let k = self.cfg.num_actions;
        let (huber, delta) = (self.cfg.learner.huber, self.cfg.learner.huber_delta as f32);
        let mut stats = UpdateStats {
            loss: 0.0,
            mean_q: 0.0,
            max_q: f32::NEG_INFINITY,
            td_errors: Vec::with_capacity(n),
        };
        let (mut loss, mut q_sum) = (0.0f64, 0.0f64);
        // dLoss/dQ: zero but at each item's action.
        w.d_out.clear();
        w.d_out.resize(n * k, 0.0);
        for i in 0..n {
            let a = w.actions[i];
            let q = q_all[i * k + a];
            let td = w.targets[i] - q;
            let (per_item, slope) = if huber && td.abs() > delta {
                (delta * (td.abs() - 0.5 * delta), delta * td.signum())
            } else {
                (0.5 * td * td, td)
            };
            loss += (per_item * w.weights[i]) as f64;
            q_sum += q as f64;
            stats.max_q = stats.max_q.max(q);
            stats.td_errors.push(td.abs());
            w.d_out[i * k + a] = -slope * w.weights[i] / n as f32;
        }
        stats.loss = (loss / n as f64) as f32;
        stats.mean_q = (q_sum / n as f64) as f32;

        // Optimize the model.
        let mut grads = w.grads.take().expect("the workspace holds gradients");
        let pass = Pass {
            x: &w.states,
            rows: n,
            outs: &w.online,
        };
        self.online
            .backward(pass, &mut w.d_out, &mut w.d_hidden, &mut grads, self.par);
        if self.cfg.learner.max_grad_norm > 0.0 {
            grads.clip_each(self.cfg.learner.max_grad_norm as f32);
        }
        let lr = self.cfg.learner.learning_rate as f32;
        self.adam.step(&mut self.online, &grads, lr);
        w.grads = Some(grads);

        // Update the target network.
        self.updates += 1;
        if self
            .updates
            .is_multiple_of(self.cfg.learner.target_update_period)
        {
            self.target.copy_from(&self.online);
        }
        Ok(stats)
    }

    /// `y = r + discount · V_target(s')` into `w.targets`, V being the target network's max
    /// over actions, or with Double DQN its value of the online network's greedy action.
    fn td_target(&self, n: usize, w: &mut Workspace) {
        let k = self.cfg.num_actions;
        self.target
            .forward(&w.next_states, n, &mut w.target, self.par);
        if self.cfg.learner.double_dqn {
            self.online
                .forward(&w.next_states, n, &mut w.greedy, self.par);
        }
        let target_q = w.target.last().expect("a network has layers");
        let greedy_q = w.greedy.last().filter(|_| self.cfg.learner.double_dqn);
        w.targets.clear();
        for i in 0..n {
            let tq = &target_q[i * k..(i + 1) * k];
            let next = match greedy_q {
                Some(g) => tq[argmax(&g[i * k..(i + 1) * k])],
                None => tq.iter().copied().fold(f32::NEG_INFINITY, f32::max),
            };
            w.targets.push(w.rewards[i] + w.discounts[i] * next);
        }
    }

    /// The TD targets `y_i` that [`update`](Self::update) would regress `batch` onto now.
    pub fn td_targets(&self, batch: &[SampledTransition]) -> Result<Vec<f32>, DqnError> {
        let mut w = Workspace::for_net(&self.online);
        let n = self.fill(batch, &mut w)?;
        self.td_target(n, &mut w);
        Ok(w.targets)
    }

    /// Checks a batch and writes its inputs and values into `w`; returns its size.
    fn fill(&self, batch: &[SampledTransition], w: &mut Workspace) -> Result<usize, DqnError> {
        if batch.is_empty() {
            return Err(DqnError::Batch("empty".into()));
        }
        for buf in [
            &mut w.states,
            &mut w.next_states,
            &mut w.weights,
            &mut w.rewards,
            &mut w.discounts,
        ] {
            buf.clear();
        }
        w.actions.clear();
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
            self.shape
                .push_input(&mut w.states, &t.state, t.prev_action);
            self.shape
                .push_input(&mut w.next_states, &t.next_state, Some(t.action));
            w.actions.push(t.action as usize);
            w.weights.push(item.weight);
            w.rewards.push(t.reward);
            w.discounts.push(if t.done {
                0.0
            } else {
                self.cfg.learner.gamma.powi(t.bootstrap_steps as i32) as f32
            });
        }
        Ok(batch.len())
    }

    /// The online weights as a safetensors file, for weight broadcasts.
    pub fn online_bytes(&self) -> Vec<u8> {
        self.policy_of(&self.online).to_bytes()
    }

    /// The target weights as a safetensors file.
    pub fn target_bytes(&self) -> Vec<u8> {
        self.policy_of(&self.target).to_bytes()
    }

    /// An inference copy of the online network.
    pub fn policy(&self) -> QPolicy {
        self.policy_of(&self.online)
    }

    fn policy_of(&self, net: &Net) -> QPolicy {
        net.policy(&self.shape)
            .expect("the networks have the configuration's shape")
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
        self.policy_of(&self.target).q_values(latents, batch)
    }

    /// Writes a checkpoint into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<(), DqnError> {
        std::fs::create_dir_all(dir).map_err(|source| DqnError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        write_file(&dir.join(ONLINE_FILE), &self.online_bytes())?;
        write_file(&dir.join(TARGET_FILE), &self.target_bytes())?;
        write_file(&dir.join(OPTIMIZER_FILE), &adam_bytes(&self.adam))?;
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
        let known = [STATE_FORMAT, STATE_FORMAT_2, STATE_FORMAT_1];
        if !known.contains(&state.format.as_str()) {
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
        let shape = cfg.shape()?;
        let online = load_net(&dir.join(ONLINE_FILE), &shape)?;
        let target = load_net(&dir.join(TARGET_FILE), &shape)?;
        let adam = if state.format == STATE_FORMAT {
            let path = dir.join(OPTIMIZER_FILE);
            let bytes = read(&path)?;
            read_adam(&bytes, &online).map_err(|reason| DqnError::File { path, reason })?
        } else {
            tracing::warn!(
                checkpoint = %dir.display(),
                format = %state.format,
                "a checkpoint of the burn learner: its weights resume, Adam's moments start afresh"
            );
            Adam::new(&online)
        };
        Ok(Dqn::assemble(
            cfg,
            shape,
            online,
            target,
            adam,
            state.updates,
        ))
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

fn read(path: &Path) -> Result<Vec<u8>, DqnError> {
    std::fs::read(path).map_err(|source| DqnError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn load_net(path: &Path, shape: &NetShape) -> Result<Net, DqnError> {
    let bytes = read(path)?;
    let policy = QPolicy::from_bytes(&bytes, shape).map_err(|e: QNetError| DqnError::File {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(Net::of_policy(&policy))
}

/// Adam's moments and step count as `optimizer.bin` ([`OPTIMIZER_FORMAT`]).
fn adam_bytes(adam: &Adam) -> Vec<u8> {
    let mut tensors = Vec::new();
    for (prefix, moments) in [("m", &adam.m), ("v", &adam.v)] {
        for (i, (w, b)) in moments.layers.iter().enumerate() {
            tensors.push((format!("{prefix}.layers.{i}.weight"), le_bytes(w)));
            tensors.push((format!("{prefix}.layers.{i}.bias"), le_bytes(b)));
        }
    }
    let views = tensors.iter().map(|(name, bytes)| {
        let view = safetensors::tensor::TensorView::new(
            safetensors::Dtype::F32,
            vec![bytes.len() / 4],
            bytes,
        )
        .expect("a tensor's bytes match its length");
        (name.clone(), view)
    });
    let metadata = std::collections::HashMap::from([
        ("format".to_string(), OPTIMIZER_FORMAT.to_string()),
        ("time".to_string(), adam.time.to_string()),
    ]);
    safetensors::serialize(views, Some(metadata)).expect("serializing Adam's state")
}

/// Adam's state for `net` from `optimizer.bin`; any mismatch (another format, a missing or
/// misshapen moment, a non-finite value) is an error.
fn read_adam(bytes: &[u8], net: &Net) -> Result<Adam, String> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| format!("not an optimizer state: {e}"))?;
    let file = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| format!("not an optimizer state: {e}"))?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(OPTIMIZER_FORMAT) {
        return Err(format!(
            "format {:?}, expected `{OPTIMIZER_FORMAT}`",
            meta.get("format")
        ));
    }
    let time: u64 = meta
        .get("time")
        .and_then(|t| t.parse().ok())
        .ok_or("no step count")?;
    let mut adam = Adam::new(net);
    let expected = 4 * net.layers.len();
    if file.names().len() != expected {
        return Err(format!(
            "{} tensors, expected {expected}",
            file.names().len()
        ));
    }
    for (prefix, moments) in [("m", &mut adam.m), ("v", &mut adam.v)] {
        for (i, (w, b)) in moments.layers.iter_mut().enumerate() {
            for (part, dst) in [("weight", w), ("bias", b)] {
                let name = format!("{prefix}.layers.{i}.{part}");
                let view = file.tensor(&name).map_err(|e| format!("{name}: {e}"))?;
                if view.dtype() != safetensors::Dtype::F32 || view.shape() != [dst.len()] {
                    return Err(format!(
                        "{name}: {:?} {:?}, expected F32 [{}]",
                        view.dtype(),
                        view.shape(),
                        dst.len()
                    ));
                }
                for (d, b) in dst.iter_mut().zip(view.data().chunks_exact(4)) {
                    *d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
                if !dst.iter().all(|x| x.is_finite()) {
                    return Err(format!("{name} holds a non-finite value"));
                }
            }
        }
    }
    adam.time = time;
    Ok(adam)
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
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
            t.action = rng.below(num_actions.clamp(MIN_ACTIONS, MAX_ACTIONS) as u64) as u8;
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
/// after three warm-up updates (at least one timed update), on `cfg.learner.threads` threads.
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
