//! The learner process: samples batches from a [`SampleSource`], updates the DQN, broadcasts
//! the weights every `weights_period` updates (and answers a query for the latest, so late
//! joiners start at once), checkpoints, and reports loss, Q-values, updates/s and policy lag on
//! its status and in `<run>/learner/metrics.csv`.
//!
//! The update itself is [`crate::dqn`], which knows nothing of zenoh or files; this module is
//! the shell around it.

use crate::checkpoint::{self, CheckpointError};
use crate::dqn::{
    DIVERGENCE_MARGIN, Divergence, DivergenceWatch, Dqn, DqnConfig, DqnError, UpdateStats,
    q_value_bound,
};
use crate::source::{RemoteReplay, SampleSource, SourceError};
use latentdrive_common::config::Config;
use latentdrive_common::keys::{Keys, Role};
use latentdrive_common::layout::RunDir;
use latentdrive_common::messages::{self, CsvLog, Flow, LearnerMetrics};
use latentdrive_common::net::{self, Clock, NetError, Presence, unix_ms};
use latentdrive_common::status::LearnerStatus;
use latentdrive_common::transition::{MAX_STEP_REWARD, SampledTransition};
use latentdrive_common::wire::{self, Message, WeightsMsg};
use latentdrive_policy::PolicyState;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error(transparent)]
    Dqn(#[from] DqnError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("invalid run name `{0}`")]
    RunName(String),
    #[error(
        "learner.colocated_replay is set: the co-located table is wired by the `latentdrive` binary (run_with)"
    )]
    Colocated,
}

fn zerr(e: impl std::fmt::Display) -> LearnerError {
    LearnerError::Zenoh(e.to_string())
}

/// How one learner runs.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LearnerOptions {
    /// Its id in keys and status.
    pub id: String,
    /// Start from the run's newest checkpoint, if it has one.
    pub resume: bool,
    /// Stop after this many updates (0: no limit).
    pub max_updates: u64,
}

/// Builds the sample source once the learner's session is open.
pub type SourceFactory<'a> =
    Box<dyn FnOnce(&zenoh::Session, &Keys) -> Result<Box<dyn SampleSource>, SourceError> + 'a>;

/// The largest Q-value the configuration's rewards allow: [`q_value_bound`] for a step reward
/// of at most [`MAX_STEP_REWARD`] plus the novelty bonus.
pub fn q_bound(cfg: &Config) -> f64 {
    q_value_bound(
        cfg.learner.gamma,
        MAX_STEP_REWARD as f64 + cfg.actor.novelty_bonus,
    )
}

/// Runs the learner on the replay service (over zenoh) until `shutdown` is set or
/// `opts.max_updates` updates are done.
pub fn run(
    cfg: &Config,
    opts: &LearnerOptions,
    shutdown: Arc<AtomicBool>,
) -> Result<LearnerStatus, LearnerError> {
    if cfg.learner.colocated_replay {
        return Err(LearnerError::Colocated);
    }
    let remote: SourceFactory = Box::new(|session, keys| {
        let source = RemoteReplay::new(
            session,
            keys,
            cfg.learner.batch_size,
            cfg.learner.requests_in_flight,
            cfg.sim.actions.len() as u8,
        )?;
        Ok(Box::new(source) as Box<dyn SampleSource>)
    });
    run_with(cfg, opts, remote, shutdown)
}

/// Runs the learner on the source `source` builds.
pub fn run_with(
    cfg: &Config,
    opts: &LearnerOptions,
    source: SourceFactory<'_>,
    shutdown: Arc<AtomicBool>,
) -> Result<LearnerStatus, LearnerError> {
    let keys =
        Keys::new(&cfg.run.name).ok_or_else(|| LearnerError::RunName(cfg.run.name.clone()))?;
    // Before the session's threads start, so that they inherit it.
    lower_priority(cfg.learner.nice);
    let learner_dir = RunDir::new(&cfg.run.dir).learner();
    std::fs::create_dir_all(&learner_dir).map_err(|source| LearnerError::Io {
        path: learner_dir.clone(),
        source,
    })?;
    let (mut dqn, mut state) = start(cfg, opts.resume)?;
    let session = net::open(&cfg.net)?;
    let mut presence = Presence::declare(&session, &keys, Role::Learner, &opts.id)?;
    let mut source = source(&session, &keys)?;
    let weights = Weights::declare(&session, &keys, cfg.sim.actions.len() as u8)?;
    weights.broadcast(&dqn, state.weights_version);
    let env_steps = EnvSteps::follow(&session, &keys, state.env_steps)?;
    let mut report = Report::new(cfg, &opts.id, &dqn, &state)?;

    let started = Instant::now();
    while !shutdown.load(Ordering::SeqCst)
        && (opts.max_updates == 0 || dqn.updates() < opts.max_updates)
    {
        let mut clock = Clock::start();
        let batch = source.next_batch()?;
        report.waiting += clock.lap(&mut report.status.time.sample_ms);
        if let Some(batch) = batch {
            let lag = policy_lag(&batch, state.weights_version);
            let stats = learn(cfg, &mut dqn, &batch, source.as_mut())?;
            report.add(&stats, lag);
            clock.lap(&mut report.status.time.update_ms);
            let updates = dqn.updates();
            if updates.is_multiple_of(cfg.learner.weights_period) {
                state.weights_version = updates / cfg.learner.weights_period;
                weights.broadcast(&dqn, state.weights_version);
                clock.lap(&mut report.status.time.weights_ms);
            }
            if updates.is_multiple_of(cfg.learner.checkpoint_every) {
                save(cfg, &dqn, &mut state, &env_steps)?;
                report.status.checkpoints += 1;
                clock.lap(&mut report.status.time.checkpoint_ms);
            }
        }
        report.status.time.total_ms = started.elapsed().as_secs_f64() * 1e3;
        if report.due() {
            report.publish(&dqn, &state, source.as_ref(), &mut presence);
        }
    }
    if dqn.updates() > 0 {
        save(cfg, &dqn, &mut state, &env_steps)?;
    }
    report.status.updates = dqn.updates();
    report.status.t_ms = unix_ms();
    presence.publish(&report.status, Duration::ZERO, true);
    Ok(report.status)
}

/// The DQN and state to start from: the newest checkpoint when resuming (and there is one),
/// otherwise a fresh DQN.
fn start(cfg: &Config, resume: bool) -> Result<(Dqn, PolicyState), LearnerError> {
    if resume && let Some((dqn, state)) = checkpoint::load_latest(cfg)? {
        tracing::info!(
            updates = state.updates,
            version = state.weights_version,
            "resumed from checkpoint"
        );
        return Ok((dqn, state));
    }
    let state = PolicyState {
        updates: 0,
        weights_version: 0,
        env_steps: 0,
        t_ms: unix_ms(),
    };
    Ok((Dqn::new(DqnConfig::from_config(cfg))?, state))
}

/// One update on `batch`, and its priorities when the replay is prioritized.
fn learn(
    cfg: &Config,
    dqn: &mut Dqn,
    batch: &[SampledTransition],
    source: &mut dyn SampleSource,
) -> Result<UpdateStats, LearnerError> {
    let stats = dqn.update(batch)?;
    if cfg.replay.prioritized {
        source.update_priorities(
            batch
                .iter()
                .zip(&stats.td_errors)
                .map(|(s, td)| (s.key, *td))
                .collect(),
        );
    }
    Ok(stats)
}

/// Learner weights version minus the version that chose each sampled action (mean).
fn policy_lag(batch: &[SampledTransition], version: u64) -> f64 {
    batch
        .iter()
        .map(|s| version.saturating_sub(s.transition.policy_version) as f64)
        .sum::<f64>()
        / batch.len().max(1) as f64
}

/// A checkpoint with the state as of now.
fn save(
    cfg: &Config,
    dqn: &Dqn,
    state: &mut PolicyState,
    env_steps: &EnvSteps,
) -> Result<(), LearnerError> {
    state.updates = dqn.updates();
    state.env_steps = env_steps.get();
    state.t_ms = unix_ms();
    checkpoint::save(cfg, dqn, state)?;
    Ok(())
}

/// The weights on `weights`: published every `weights_period` updates and the latest answered
/// on query. Congestion control Drop: a cut-off or stalled actor must never block the learner
/// (or a router forwarding to it); weights are latest-wins and actors query for missed ones.
struct Weights {
    publisher: zenoh::pubsub::Publisher<'static>,
    latest: Arc<Mutex<Vec<u8>>>,
    num_actions: u8,
    _queryable: zenoh::query::Queryable<()>,
}

impl Weights {
    fn declare(
        session: &zenoh::Session,
        keys: &Keys,
        num_actions: u8,
    ) -> Result<Weights, LearnerError> {
        let publisher = session
            .declare_publisher(keys.weights())
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(zerr)?;
        let latest = Arc::new(Mutex::new(Vec::<u8>::new()));
        let answer = latest.clone();
        let key = keys.weights();
        let queryable = session
            .declare_queryable(keys.weights())
            .callback(move |q| {
                let body = answer.lock().map(|b| b.clone()).unwrap_or_default();
                if !body.is_empty() {
                    let _ = q.reply(&key, body).wait();
                }
            })
            .wait()
            .map_err(zerr)?;
        Ok(Weights {
            publisher,
            latest,
            num_actions,
            _queryable: queryable,
        })
    }

    fn broadcast(&self, dqn: &Dqn, version: u64) {
        let bytes = wire::encode(
            0,
            version,
            &Message::Weights(WeightsMsg {
                version,
                updates: dqn.updates(),
                num_actions: self.num_actions,
                safetensors: dqn.online_bytes(),
            }),
        );
        if let Ok(mut l) = self.latest.lock() {
            *l = bytes.clone();
        }
        if let Err(e) = self.publisher.put(bytes).wait() {
            tracing::warn!(error = %e, "weights broadcast failed");
        }
    }
}

/// The global environment-step count (ε's schedule position) as the replay service's flow
/// signal last said, for checkpoints.
struct EnvSteps {
    steps: Arc<AtomicU64>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl EnvSteps {
    fn follow(session: &zenoh::Session, keys: &Keys, start: u64) -> Result<EnvSteps, LearnerError> {
        let steps = Arc::new(AtomicU64::new(start));
        let into = steps.clone();
        let sub = session
            .declare_subscriber(keys.replay_flow())
            .callback(move |s| {
                if let Ok(f) = messages::parse::<Flow>(&s.payload().to_bytes()) {
                    into.store(f.env_steps, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(zerr)?;
        Ok(EnvSteps { steps, _sub: sub })
    }

    fn get(&self) -> u64 {
        self.steps.load(Ordering::Relaxed)
    }
}

/// Each second's status and metrics row: means over the second's updates, the divergence
/// watch on its largest Q.
struct Report {
    status: LearnerStatus,
    metrics: CsvLog<LearnerMetrics>,
    divergence: DivergenceWatch,
    window: (Instant, u64),
    waiting: Duration,
    loss: f64,
    q: f64,
    lag: f64,
    n: u64,
    max_q: f64,
}

impl Report {
    fn new(cfg: &Config, id: &str, dqn: &Dqn, state: &PolicyState) -> Result<Report, LearnerError> {
        let path = RunDir::new(&cfg.run.dir).learner_metrics();
        let metrics =
            CsvLog::open(&path, true).map_err(|source| LearnerError::Io { path, source })?;
        let divergence = DivergenceWatch::new(q_bound(cfg));
        let mut status = LearnerStatus::new(id);
        status.updates = dqn.updates();
        status.weights_version = state.weights_version;
        status.q_bound = divergence.bound();
        Ok(Report {
            status,
            metrics,
            divergence,
            window: (Instant::now(), dqn.updates()),
            waiting: Duration::ZERO,
            loss: 0.0,
            q: 0.0,
            lag: 0.0,
            n: 0,
            max_q: f64::NEG_INFINITY,
        })
    }

    fn add(&mut self, stats: &UpdateStats, lag: f64) {
        self.loss += stats.loss as f64;
        self.q += stats.mean_q as f64;
        self.max_q = self.max_q.max(stats.max_q as f64);
        self.lag += lag;
        self.n += 1;
    }

    fn due(&self) -> bool {
        self.window.0.elapsed() >= Duration::from_secs(1)
    }

    /// Closes the window: status fields, a metrics row (when it had updates), the divergence
    /// warning when max Q crosses the bound, the status published.
    fn publish(
        &mut self,
        dqn: &Dqn,
        state: &PolicyState,
        source: &dyn SampleSource,
        presence: &mut Presence,
    ) {
        let s = &mut self.status;
        let dt = self.window.0.elapsed().as_secs_f64();
        s.updates = dqn.updates();
        s.updates_per_sec = (dqn.updates() - self.window.1) as f64 / dt;
        s.weights_version = state.weights_version;
        s.waiting_for_samples_ms += self.waiting.as_millis() as u64;
        s.rejected = source.wire_stats();
        s.t_ms = unix_ms();
        if self.n > 0 {
            let n = self.n as f64;
            (s.loss, s.mean_q, s.max_q, s.policy_lag) =
                (self.loss / n, self.q / n, self.max_q, self.lag / n);
            warn_on_divergence(&mut self.divergence, s.updates, self.max_q);
            s.q_diverged = self.divergence.above();
            let row = LearnerMetrics {
                t_ms: s.t_ms,
                updates: s.updates,
                updates_per_sec: s.updates_per_sec,
                loss: s.loss,
                mean_q: s.mean_q,
                max_q: s.max_q,
                policy_lag: s.policy_lag,
                weights_version: s.weights_version,
            };
            if let Err(e) = self.metrics.push(&row) {
                tracing::warn!(error = %e, "metrics row not written");
            }
        }
        presence.publish(&self.status, Duration::ZERO, true);
        self.window = (Instant::now(), dqn.updates());
        self.waiting = Duration::ZERO;
        (self.loss, self.q, self.lag, self.n) = (0.0, 0.0, 0.0, 0);
        self.max_q = f64::NEG_INFINITY;
    }
}

/// Logs once when max Q crosses the divergence limit and once when it comes back.
fn warn_on_divergence(watch: &mut DivergenceWatch, updates: u64, max_q: f64) {
    let (bound, limit) = (watch.bound(), watch.limit());
    match watch.observe(max_q) {
        Some(Divergence::Crossed) => tracing::warn!(
            updates,
            max_q,
            bound,
            limit,
            "Q-values diverged: max Q is {:.0} % above the largest possible return \
             (1 + novelty bonus) / (1 - gamma), more than the {:.0} % allowed; \
             consider a lower gamma, learner.huber or learner.max_grad_norm",
            (max_q / bound - 1.0) * 100.0,
            DIVERGENCE_MARGIN * 100.0
        ),
        Some(Divergence::Recovered) => tracing::info!(
            updates,
            max_q,
            bound,
            limit,
            "max Q is back within {:.0} % of the return bound",
            DIVERGENCE_MARGIN * 100.0
        ),
        None => {}
    }
}

/// Lowers this thread's CPU priority to `nice` (threads it starts afterwards inherit it);
/// 0 leaves it alone. A refusal is logged, never fatal.
fn lower_priority(nice: u8) {
    if nice == 0 {
        return;
    }
    // SAFETY: plain system calls on the calling thread, with no pointers.
    let result = unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice as libc::c_int)
    };
    if result == 0 {
        tracing::info!(
            nice,
            "the learner runs at a lower CPU priority (learner.nice)"
        );
    } else {
        tracing::warn!(nice, "could not lower the learner's CPU priority");
    }
}
