//! The learner process: samples batches, updates the DQN, broadcasts weights every
//! `weights_period` updates (and answers a query for the latest, so late joiners start at
//! once), checkpoints, and reports loss, Q-values, updates/s and policy lag.
//!
//! Batches come from a [`SampleSource`]: the replay service over zenoh (several requests kept
//! in flight to hide the round trip) or a table inside this process (`colocated_replay`).

use crate::dqn::{
    DIVERGENCE_MARGIN, Divergence, DivergenceWatch, Dqn, DqnConfig, DqnError, q_value_bound,
};
use latentdrive_common::config::Config;
use latentdrive_common::keys::{Keys, Role};
use latentdrive_common::messages::JSON_VERSION;
use latentdrive_common::net::{self, NetError, Presence, unix_ms};
use latentdrive_common::transition::{MAX_STEP_REWARD, SampledTransition};
use latentdrive_common::wire::{
    self, Limits, Message, PriorityUpdate, SampleRequest, WeightsMsg, WireStats,
};
use latentdrive_replay::ingest::Ingest;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error(transparent)]
    Dqn(#[from] DqnError),
    #[error(transparent)]
    Persist(#[from] latentdrive_replay::persist::PersistError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("invalid run name `{0}`")]
    RunName(String),
}

fn zerr(e: impl std::fmt::Display) -> LearnerError {
    LearnerError::Zenoh(e.to_string())
}

/// Where batches come from (Acme's "dataset" side of a learner).
pub trait SampleSource {
    /// The next batch, or `None` if none arrived within a short wait.
    fn next_batch(&mut self) -> Result<Option<Vec<SampledTransition>>, LearnerError>;
    /// New priorities for sampled keys (prioritized replay).
    fn update_priorities(&mut self, updates: Vec<(u64, f32)>);
}

/// The replay service, queried over zenoh with `in_flight` requests outstanding.
pub struct RemoteReplay {
    session: zenoh::Session,
    key: String,
    priorities: zenoh::pubsub::Publisher<'static>,
    batch_size: usize,
    in_flight: usize,
    pending: VecDeque<(
        u64,
        zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
        Instant,
    )>,
    next_id: u64,
    sequence: u64,
    limits: Limits,
    pub wire: WireStats,
}

/// How long a sample query may take (the replay service waits for the rate limiter).
const QUERY_TIMEOUT: Duration = Duration::from_secs(10);

impl RemoteReplay {
    pub fn new(
        session: &zenoh::Session,
        keys: &Keys,
        batch_size: usize,
        in_flight: usize,
        num_actions: u8,
    ) -> Result<Self, LearnerError> {
        let priorities = session
            .declare_publisher(keys.priorities())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(zerr)?;
        Ok(RemoteReplay {
            session: session.clone(),
            key: keys.replay_sample(),
            priorities,
            batch_size,
            in_flight: in_flight.max(1),
            pending: VecDeque::new(),
            next_id: 0,
            sequence: 0,
            limits: Limits {
                num_actions,
                max_items: batch_size.max(1),
                ..Limits::default()
            },
            wire: WireStats::default(),
        })
    }

    fn request(&mut self) -> Result<(), LearnerError> {
        let id = self.next_id;
        self.next_id += 1;
        let body = wire::encode(
            0,
            id,
            &Message::SampleRequest(SampleRequest {
                request_id: id,
                batch_size: self.batch_size as u32,
            }),
        );
        let replies = self
            .session
            .get(&self.key)
            .payload(body)
            .timeout(QUERY_TIMEOUT)
            .wait()
            .map_err(zerr)?;
        self.pending.push_back((id, replies, Instant::now()));
        Ok(())
    }
}

impl SampleSource for RemoteReplay {
    fn next_batch(&mut self) -> Result<Option<Vec<SampledTransition>>, LearnerError> {
        while self.pending.len() < self.in_flight {
            self.request()?;
        }
        let Some((id, replies, since)) = self.pending.pop_front() else {
            return Ok(None);
        };
        match replies.recv_timeout(Duration::from_millis(50)) {
            Ok(Some(reply)) => {
                let Ok(sample) = reply.result() else {
                    // An error reply; ask again.
                    return Ok(None);
                };
                match wire::decode(&sample.payload().to_bytes(), &self.limits) {
                    Ok((_, Message::SampleBatch(b))) if b.request_id == id => {
                        self.wire.accept();
                        Ok(Some(b.items))
                    }
                    Ok(_) => {
                        self.wire.rejected += 1;
                        Ok(None)
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "rejected a sample batch");
                        self.wire.reject(&e);
                        Ok(None)
                    }
                }
            }
            // Still waiting: keep its place at the front.
            Ok(None) if since.elapsed() < QUERY_TIMEOUT => {
                self.pending.push_front((id, replies, since));
                Ok(None)
            }
            // Timed out or the replay service is gone: the next call asks again.
            _ => Ok(None),
        }
    }

    fn update_priorities(&mut self, updates: Vec<(u64, f32)>) {
        let bytes = wire::encode(
            0,
            self.sequence,
            &Message::Priorities(PriorityUpdate { updates }),
        );
        self.sequence += 1;
        if let Err(e) = self.priorities.put(bytes).wait() {
            tracing::debug!(error = %e, "priority update not published");
        }
    }
}

/// A replay table inside the learner's process, fed by the same transition subscription.
pub struct ColocatedReplay {
    ingest: Ingest,
    rx: mpsc::Receiver<Vec<u8>>,
    batch_size: usize,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl ColocatedReplay {
    pub fn new(
        session: &zenoh::Session,
        keys: &Keys,
        cfg: &Config,
        dir: &Path,
    ) -> Result<Self, LearnerError> {
        let ingest = Ingest::open(&cfg.replay, cfg.sim.actions.len() as u8, Some(dir))?;
        let (tx, rx) = mpsc::channel();
        let sub = session
            .declare_subscriber(keys.transitions_all())
            .callback(move |s| {
                let _ = tx.send(s.payload().to_bytes().into_owned());
            })
            .wait()
            .map_err(zerr)?;
        Ok(ColocatedReplay {
            ingest,
            rx,
            batch_size: cfg.learner.batch_size,
            _sub: sub,
        })
    }
}

impl SampleSource for ColocatedReplay {
    fn next_batch(&mut self) -> Result<Option<Vec<SampledTransition>>, LearnerError> {
        let deadline = Instant::now() + Duration::from_millis(50);
        loop {
            while let Ok(bytes) = self.rx.try_recv() {
                self.ingest.on_transitions(&bytes)?;
            }
            self.ingest.drain_pending()?;
            if let Ok(batch) = self.ingest.sample(self.batch_size) {
                return Ok(Some(batch));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            if let Ok(bytes) = self.rx.recv_timeout(Duration::from_millis(5)) {
                self.ingest.on_transitions(&bytes)?;
            }
        }
    }

    fn update_priorities(&mut self, updates: Vec<(u64, f32)>) {
        let updates: Vec<(u64, f64)> = updates.into_iter().map(|(k, p)| (k, p as f64)).collect();
        self.ingest.table.update_priorities(&updates);
    }
}

/// `status/learner/<id>`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LearnerStatus {
    pub v: u32,
    pub role: &'static str,
    pub id: String,
    pub updates: u64,
    pub updates_per_sec: f64,
    pub loss: f64,
    pub mean_q: f64,
    pub max_q: f64,
    /// The largest Q a return can have, `(1 + novelty bonus) / (1 − γ)` (null for γ = 1).
    pub q_bound: f64,
    /// The last second's max Q was more than `DIVERGENCE_MARGIN` (10 %) above `q_bound`: the
    /// Q-values have diverged.
    pub q_diverged: bool,
    /// Learner weights version minus the version that chose each sampled action (mean).
    pub policy_lag: f64,
    pub weights_version: u64,
    pub checkpoints: u64,
    pub waiting_for_samples_ms: u64,
    pub rejected: WireStats,
    pub t_ms: u64,
}

/// The largest Q-value the configuration's rewards allow: [`q_value_bound`] for a step reward
/// of at most [`MAX_STEP_REWARD`] plus the novelty bonus.
pub fn q_bound(cfg: &Config) -> f64 {
    q_value_bound(
        cfg.learner.gamma,
        MAX_STEP_REWARD as f64 + cfg.actor.novelty_bonus,
    )
}

/// The DQN hyperparameters of a configuration.
pub fn dqn_config(cfg: &Config) -> DqnConfig {
    DqnConfig {
        num_actions: cfg.sim.actions.len(),
        gamma: cfg.learner.gamma,
        learning_rate: cfg.learner.learning_rate,
        target_update_period: cfg.learner.target_update_period,
        double_dqn: cfg.learner.double_dqn,
        huber: cfg.learner.huber,
        seed: cfg.learner.seed,
        max_grad_norm: cfg.learner.max_grad_norm,
        ..DqnConfig::default()
    }
}

/// What a checkpoint adds to the DQN's own files.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LearnerState {
    pub updates: u64,
    pub weights_version: u64,
    /// Environment steps the replay service had accepted (ε's schedule position).
    pub env_steps: u64,
    pub t_ms: u64,
}

/// `<run dir>/learner`.
pub fn learner_dir(cfg: &Config) -> PathBuf {
    Path::new(&cfg.run.dir).join("learner")
}

/// Complete checkpoints in `<run dir>/learner/checkpoints`, oldest first.
pub fn checkpoints(cfg: &Config) -> Vec<PathBuf> {
    let dir = learner_dir(cfg).join("checkpoints");
    let mut out: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("learner_state.json").exists())
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes a checkpoint (the DQN's files, the learner's state, the configuration) and keeps
/// the newest three.
pub fn save_checkpoint(
    cfg: &Config,
    dqn: &Dqn,
    state: &LearnerState,
) -> Result<PathBuf, LearnerError> {
    let root = learner_dir(cfg).join("checkpoints");
    let dir = root.join(format!("{:012}", state.updates));
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    dqn.save(&dir)?;
    let toml_path = dir.join("config.toml");
    std::fs::write(&toml_path, cfg.to_toml()).map_err(io(&toml_path))?;
    // Written last: its presence marks the checkpoint complete.
    let state_path = dir.join("learner_state.json");
    let tmp = dir.join("learner_state.json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(state).unwrap_or_default()).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &state_path).map_err(io(&state_path))?;
    let all = checkpoints(cfg);
    for old in all.iter().take(all.len().saturating_sub(3)) {
        let _ = std::fs::remove_dir_all(old);
    }
    Ok(dir)
}

/// The DQN and state of the newest checkpoint, if any.
pub fn load_latest(cfg: &Config) -> Result<Option<(Dqn, LearnerState)>, LearnerError> {
    let Some(dir) = checkpoints(cfg).pop() else {
        return Ok(None);
    };
    let state_path = dir.join("learner_state.json");
    let text = std::fs::read(&state_path).map_err(io(&state_path))?;
    let state: LearnerState = serde_json::from_slice(&text).map_err(|e| LearnerError::Io {
        path: state_path.clone(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
    })?;
    let dqn = Dqn::load(&dir, dqn_config(cfg))?;
    Ok(Some((dqn, state)))
}

/// Runs the learner until `shutdown` is set or `max_updates` (0: no limit) updates are done.
pub fn run(
    cfg: &Config,
    id: &str,
    resume: bool,
    max_updates: u64,
    shutdown: Arc<AtomicBool>,
) -> Result<LearnerStatus, LearnerError> {
    let keys =
        Keys::new(&cfg.run.name).ok_or_else(|| LearnerError::RunName(cfg.run.name.clone()))?;
    let dir = learner_dir(cfg);
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let (mut dqn, mut state) = match resume.then(|| load_latest(cfg)).transpose()?.flatten() {
        Some((dqn, state)) => {
            tracing::info!(
                updates = state.updates,
                version = state.weights_version,
                "resumed from checkpoint"
            );
            (dqn, state)
        }
        None => (
            Dqn::new(dqn_config(cfg))?,
            LearnerState {
                updates: 0,
                weights_version: 0,
                env_steps: 0,
                t_ms: unix_ms(),
            },
        ),
    };
    let session = net::open(&cfg.net)?;
    let mut presence = Presence::declare(&session, &keys, Role::Learner, id)?;
    let num_actions = cfg.sim.actions.len() as u8;
    let mut source: Box<dyn SampleSource> = if cfg.learner.colocated_replay {
        Box::new(ColocatedReplay::new(
            &session,
            &keys,
            cfg,
            &dir.join("replay"),
        )?)
    } else {
        Box::new(RemoteReplay::new(
            &session,
            &keys,
            cfg.learner.batch_size,
            cfg.learner.requests_in_flight,
            num_actions,
        )?)
    };

    // Weights: published every `weights_period` updates, the latest answered on query.
    // Congestion control Drop: a cut-off or stalled actor must never block the learner (or a
    // router forwarding to it); weights are latest-wins and actors query for missed ones.
    let weights_pub = session
        .declare_publisher(keys.weights())
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .wait()
        .map_err(zerr)?;
    let latest = Arc::new(Mutex::new(Vec::<u8>::new()));
    let answer = latest.clone();
    let weights_key = keys.weights();
    let _weights_q = session
        .declare_queryable(keys.weights())
        .callback(move |q| {
            let body = answer.lock().map(|b| b.clone()).unwrap_or_default();
            if !body.is_empty() {
                let _ = q.reply(&weights_key, body).wait();
            }
        })
        .wait()
        .map_err(zerr)?;
    let broadcast = |dqn: &Dqn, version: u64| {
        let bytes = wire::encode(
            0,
            version,
            &Message::Weights(WeightsMsg {
                version,
                updates: dqn.updates(),
                num_actions,
                safetensors: dqn.online_bytes(),
            }),
        );
        if let Ok(mut l) = latest.lock() {
            *l = bytes.clone();
        }
        if let Err(e) = weights_pub.put(bytes).wait() {
            tracing::warn!(error = %e, "weights broadcast failed");
        }
    };
    broadcast(&dqn, state.weights_version);
    // The global environment-step count (ε's schedule position) goes into checkpoints.
    let env_steps = Arc::new(std::sync::atomic::AtomicU64::new(state.env_steps));
    let steps_in = env_steps.clone();
    let _flow =
        session
            .declare_subscriber(keys.replay_flow())
            .callback(move |s| {
                if let Ok(f) = latentdrive_common::messages::parse::<
                    latentdrive_common::messages::Flow,
                >(&s.payload().to_bytes())
                {
                    steps_in.store(f.env_steps, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(zerr)?;

    let metrics_path = dir.join("metrics.csv");
    let new_file = !metrics_path.exists();
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io(&metrics_path))?;
    if new_file {
        writeln!(
            metrics,
            "t_ms,updates,updates_per_sec,loss,mean_q,max_q,policy_lag,weights_version"
        )
        .map_err(io(&metrics_path))?;
    }
    let mut status = LearnerStatus {
        v: JSON_VERSION,
        role: "learner",
        id: id.to_string(),
        updates: dqn.updates(),
        weights_version: state.weights_version,
        ..LearnerStatus::default()
    };
    let (mut acc_loss, mut acc_q, mut acc_lag, mut acc_n) = (0.0f64, 0.0f64, 0.0f64, 0u64);
    let mut max_q = f64::NEG_INFINITY;
    let mut divergence = DivergenceWatch::new(q_bound(cfg));
    status.q_bound = divergence.bound();
    let mut window = (Instant::now(), dqn.updates());
    let mut waiting = Duration::ZERO;

    while !shutdown.load(Ordering::SeqCst) && (max_updates == 0 || dqn.updates() < max_updates) {
        let t = Instant::now();
        let batch = source.next_batch()?;
        waiting += t.elapsed();
        if let Some(batch) = batch {
            let lag = batch
                .iter()
                .map(|s| {
                    state
                        .weights_version
                        .saturating_sub(s.transition.policy_version) as f64
                })
                .sum::<f64>()
                / batch.len().max(1) as f64;
            let stats = dqn.update(&batch)?;
            if cfg.replay.prioritized {
                source.update_priorities(
                    batch
                        .iter()
                        .zip(&stats.td_errors)
                        .map(|(s, td)| (s.key, *td))
                        .collect(),
                );
            }
            acc_loss += stats.loss as f64;
            acc_q += stats.mean_q as f64;
            max_q = max_q.max(stats.max_q as f64);
            acc_lag += lag;
            acc_n += 1;
            let updates = dqn.updates();
            if updates % cfg.learner.weights_period == 0 {
                state.weights_version = updates / cfg.learner.weights_period;
                broadcast(&dqn, state.weights_version);
            }
            if updates % cfg.learner.checkpoint_every == 0 {
                state.updates = updates;
                state.env_steps = env_steps.load(Ordering::Relaxed);
                state.t_ms = unix_ms();
                save_checkpoint(cfg, &dqn, &state)?;
                status.checkpoints += 1;
            }
        }
        if window.0.elapsed() >= Duration::from_secs(1) {
            let dt = window.0.elapsed().as_secs_f64();
            status.updates = dqn.updates();
            status.updates_per_sec = (dqn.updates() - window.1) as f64 / dt;
            if acc_n > 0 {
                status.loss = acc_loss / acc_n as f64;
                status.mean_q = acc_q / acc_n as f64;
                status.max_q = max_q;
                status.policy_lag = acc_lag / acc_n as f64;
                match divergence.observe(max_q) {
                    Some(Divergence::Crossed) => tracing::warn!(
                        updates = status.updates,
                        max_q,
                        bound = divergence.bound(),
                        limit = divergence.limit(),
                        "Q-values diverged: max Q is {:.0} % above the largest possible return \
                         (1 + novelty bonus) / (1 - gamma), more than the {:.0} % allowed; \
                         consider a lower gamma, learner.huber or learner.max_grad_norm",
                        (max_q / divergence.bound() - 1.0) * 100.0,
                        DIVERGENCE_MARGIN * 100.0
                    ),
                    Some(Divergence::Recovered) => tracing::info!(
                        updates = status.updates,
                        max_q,
                        bound = divergence.bound(),
                        limit = divergence.limit(),
                        "max Q is back within {:.0} % of the return bound",
                        DIVERGENCE_MARGIN * 100.0
                    ),
                    None => {}
                }
                status.q_diverged = divergence.above();
            }
            status.weights_version = state.weights_version;
            status.waiting_for_samples_ms += waiting.as_millis() as u64;
            status.t_ms = unix_ms();
            if acc_n > 0 {
                let _ = writeln!(
                    metrics,
                    "{},{},{:.2},{:.6},{:.4},{:.4},{:.3},{}",
                    status.t_ms,
                    status.updates,
                    status.updates_per_sec,
                    status.loss,
                    status.mean_q,
                    status.max_q,
                    status.policy_lag,
                    status.weights_version
                );
            }
            presence.publish(&status, Duration::ZERO, true);
            (acc_loss, acc_q, acc_lag, acc_n, max_q) = (0.0, 0.0, 0.0, 0, f64::NEG_INFINITY);
            window = (Instant::now(), dqn.updates());
            waiting = Duration::ZERO;
        }
    }
    state.updates = dqn.updates();
    state.env_steps = env_steps.load(Ordering::Relaxed);
    state.t_ms = unix_ms();
    if state.updates > 0 {
        save_checkpoint(cfg, &dqn, &state)?;
    }
    status.updates = dqn.updates();
    status.t_ms = unix_ms();
    presence.publish(&status, Duration::ZERO, true);
    Ok(status)
}
