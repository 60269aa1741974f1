//! The actor process: N environments, the encoder, ε-greedy actions with the newest weights,
//! transitions published over zenoh.
//!
//! The environment loop never waits on the network: weights arrive through a subscriber
//! callback into a slot the loop looks at once per step; transitions are published with
//! congestion control `Block` while a replay service is alive, and held in a bounded outbox
//! while none is (so a restarted replay service receives them).

use crate::explore::{LinearEpsilon, ape_x_epsilon};
use crate::nstep::NStep;
use latentdrive_common::config::Config;
use latentdrive_common::keys::{Keys, Role};
use latentdrive_common::messages::{self, EpisodeSummary, Flow, JSON_VERSION};
use latentdrive_common::net::{self, NetError, Presence, unix_ms};
use latentdrive_common::transition::{LATENT_DIM, Latent, Transition};
use latentdrive_common::wire::{self, Limits, Message};
use latentdrive_common::{Rng, config::SimConfig};
use latentdrive_learner::qnet::QPolicy;
use latentdrive_perception::LatentEncoder;
use latentdrive_sim::{Gpu, Scenario, StepInfo, VecEnv};
use serde::Serialize;
use std::collections::VecDeque;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error("loading the encoder from {path}: {reason}")]
    Encoder { path: String, reason: String },
    #[error(transparent)]
    Sim(#[from] latentdrive_sim::SimError),
    #[error(transparent)]
    Render(#[from] latentdrive_sim::render::RenderError),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("invalid run name `{0}`")]
    RunName(String),
}

fn zerr(e: impl std::fmt::Display) -> ActorError {
    ActorError::Zenoh(e.to_string())
}

/// Transition batches held while no replay service is alive; beyond this the oldest go.
const OUTBOX_BATCHES: usize = 4096;
/// Without a weights broadcast for this long, the actor queries the latest.
const WEIGHTS_REFRESH: Duration = Duration::from_secs(5);
/// A flow signal older than this is ignored (the replay service may be gone).
const FLOW_STALE: Duration = Duration::from_secs(2);

/// The episode seed of actor `actor`'s `k`-th episode in env `env`: disjoint across actors
/// and envs, and below the evaluation seeds.
pub fn episode_seed(base: u64, actor: u32, env: usize, k: u64) -> u64 {
    let mut r = Rng::stream(base, ((actor as u64) << 32) | env as u64);
    for _ in 0..k % 4096 {
        r.next_u64();
    }
    (r.next_u64() ^ k.wrapping_mul(0x9E37_79B9)) % 500_000
}

/// What the actor reports on `status/actor/<id>`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ActorStatus {
    pub v: u32,
    pub role: &'static str,
    pub id: u32,
    pub envs: usize,
    pub env_steps: u64,
    pub global_env_steps: u64,
    pub steps_per_sec: f64,
    pub episodes: u64,
    pub recent_success_rate: f64,
    pub recent_return: f64,
    pub epsilon: f64,
    pub policy_version: u64,
    pub weights_received: u64,
    pub rejected_weights: u64,
    pub transitions_sent: u64,
    pub batches_sent: u64,
    pub outbox_batches: usize,
    pub dropped_batches: u64,
    pub replay_alive: bool,
    pub paused_for_replay_ms: u64,
    pub t_ms: u64,
}

/// Per-environment bookkeeping of the running episode.
struct EpisodeStats {
    ret: f64,
    sum_l: f64,
    sum_r: f64,
    in_lane: u32,
    sum_dsteer: f64,
    last_steer: f32,
    steps: u32,
    episode: u64,
}

impl EpisodeStats {
    fn new(episode: u64) -> Self {
        EpisodeStats {
            ret: 0.0,
            sum_l: 0.0,
            sum_r: 0.0,
            in_lane: 0,
            sum_dsteer: 0.0,
            last_steer: 0.0,
            steps: 0,
            episode,
        }
    }

    fn add(&mut self, info: &StepInfo) {
        self.ret += info.reward as f64;
        self.sum_l += info.l as f64;
        self.sum_r += info.r as f64;
        if info.l == 0.0 && info.r == 0.0 {
            self.in_lane += 1;
        }
        if self.steps > 0 {
            self.sum_dsteer += (info.steer - self.last_steer).abs() as f64;
        }
        self.last_steer = info.steer;
        self.steps += 1;
    }
}

/// Whether a finished episode counts as a success: it ran to the step limit without crashing
/// or leaving the road.
pub fn is_success(info: &StepInfo, cfg: &SimConfig) -> bool {
    info.truncated && !info.terminated && info.step >= cfg.max_episode_steps
}

/// The incarnation part of sequence numbers (high 24 bits): a restarted actor is told apart
/// from a late message of its previous life.
pub fn sequence_base() -> u64 {
    ((unix_ms() / 1000) & 0xFF_FFFF) << 40
}

/// The latest weights a subscriber has seen, for the loop to pick up.
#[derive(Default)]
struct WeightsSlot {
    latest: Option<(u64, Vec<u8>, u8)>,
    received: u64,
    rejected: u64,
}

/// Runs actor `id` until `shutdown` is set or `max_steps` environment steps (this actor's,
/// 0: no limit) have been taken.
pub fn run(
    cfg: &Config,
    id: u32,
    actors: usize,
    max_steps: u64,
    shutdown: Arc<AtomicBool>,
) -> Result<ActorStatus, ActorError> {
    let keys = Keys::new(&cfg.run.name).ok_or_else(|| ActorError::RunName(cfg.run.name.clone()))?;
    let encoder_dir = Path::new(&cfg.actor.encoder);
    let encoder = LatentEncoder::load(encoder_dir).map_err(|e| ActorError::Encoder {
        path: encoder_dir.display().to_string(),
        reason: e.to_string(),
    })?;
    let session = net::open(&cfg.net)?;
    let mut presence = Presence::declare(&session, &keys, Role::Actor, &id.to_string())?;
    let num_actions = cfg.sim.actions.len();
    let limits = Limits {
        num_actions: num_actions as u8,
        ..Limits::default()
    };

    // Weights: a callback stores the newest; the loop applies it.
    let slot = Arc::new(Mutex::new(WeightsSlot::default()));
    let store_weights = {
        let slot = slot.clone();
        move |bytes: &[u8]| {
            let Ok(mut s) = slot.lock() else { return };
            match wire::decode(bytes, &limits) {
                Ok((_, Message::Weights(w))) => {
                    s.received += 1;
                    if s.latest.as_ref().is_none_or(|(v, _, _)| w.version > *v) {
                        s.latest = Some((w.version, w.safetensors, w.num_actions));
                    }
                }
                Ok(_) => s.rejected += 1,
                Err(e) => {
                    s.rejected += 1;
                    tracing::warn!(error = %e, "rejected a weights message");
                }
            }
        }
    };
    let on_weights = store_weights.clone();
    let refresh_weights = store_weights.clone();
    let _weights_sub = session
        .declare_subscriber(keys.weights())
        .callback(move |sample| on_weights(&sample.payload().to_bytes()))
        .wait()
        .map_err(zerr)?;
    // A late joiner asks for the current weights at once.
    if let Ok(replies) = session
        .get(keys.weights())
        .timeout(Duration::from_secs(2))
        .wait()
    {
        while let Ok(reply) = replies
            .recv_timeout(Duration::from_secs(2))
            .map_err(|_| ())
            .and_then(|r| r.ok_or(()))
        {
            if let Ok(sample) = reply.result() {
                store_weights(&sample.payload().to_bytes());
            }
        }
    }

    // Flow signal from the replay service, and whether one is alive.
    let flow: Arc<Mutex<Option<(Flow, Instant)>>> = Arc::new(Mutex::new(None));
    let flow_in = flow.clone();
    let _flow_sub = session
        .declare_subscriber(keys.replay_flow())
        .callback(
            move |sample| match messages::parse::<Flow>(&sample.payload().to_bytes()) {
                Ok(f) => {
                    if let Ok(mut l) = flow_in.lock() {
                        *l = Some((f, Instant::now()));
                    }
                }
                Err(e) => tracing::warn!(error = %e, "rejected a flow message"),
            },
        )
        .wait()
        .map_err(zerr)?;
    let replays_alive = Arc::new(AtomicUsize::new(0));
    let alive_in = replays_alive.clone();
    let _alive_sub = session
        .liveliness()
        .declare_subscriber(keys.alive_all(Some(Role::Replay)))
        .history(true)
        .callback(move |sample| match sample.kind() {
            zenoh::sample::SampleKind::Put => {
                alive_in.fetch_add(1, Ordering::SeqCst);
            }
            zenoh::sample::SampleKind::Delete => {
                let _ = alive_in.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                    Some(n.saturating_sub(1))
                });
            }
        })
        .wait()
        .map_err(zerr)?;

    let publisher = session
        .declare_publisher(keys.transitions(id))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(zerr)?;
    let episode_key = keys.episodes(id);

    // The environments.
    let n = cfg.actor.envs;
    let gpu = Gpu::new()?;
    let mut next_episode = vec![0u64; n];
    let scenario = |env: usize, k: u64| {
        Scenario::from_config(&cfg.sim, episode_seed(cfg.actor.seed, id, env, k))
    };
    let scenarios: Vec<Scenario> = (0..n).map(|i| scenario(i, 0)).collect();
    let mut env = VecEnv::new(cfg.sim.clone(), &scenarios, Some(gpu))?;
    let mut stats: Vec<EpisodeStats> = (0..n)
        .map(|i| EpisodeStats::new(actor_episode(id, i, 0)))
        .collect();
    next_episode.iter_mut().for_each(|k| *k = 1);
    let mut latents: Vec<Latent> = to_latents(&encoder.encode(env.rgb_batch(), n));
    let mut nsteps: Vec<NStep> = (0..n)
        .map(|_| NStep::new(cfg.actor.n_step, cfg.learner.gamma as f32))
        .collect();

    let schedule = LinearEpsilon {
        start: cfg.actor.epsilon_start,
        end: cfg.actor.epsilon_end,
        decay_steps: cfg.actor.epsilon_decay_steps,
    };
    let fixed_epsilon = cfg
        .actor
        .per_actor_epsilon
        .then(|| ape_x_epsilon(cfg.actor.per_actor_epsilon_base, id as usize, actors.max(1)));
    let mut rng = Rng::stream(cfg.actor.seed, 0xAC70_0000 + id as u64);
    let mut novelty = (cfg.actor.novelty_bonus > 0.0).then(|| {
        crate::novelty::Novelty::new(
            cfg.actor.novelty_bonus as f32,
            cfg.actor.novelty_bits,
            cfg.actor.seed,
        )
    });
    let mut policy: Option<QPolicy> = None;
    let mut version = 0u64;
    let mut sequence = sequence_base();
    let mut outgoing: Vec<Transition> = Vec::with_capacity(cfg.actor.publish_batch);
    let mut outbox: VecDeque<Vec<u8>> = VecDeque::new();
    let mut status = ActorStatus {
        v: JSON_VERSION,
        role: "actor",
        id,
        envs: n,
        ..ActorStatus::default()
    };
    let mut recent: VecDeque<(bool, f64)> = VecDeque::new();
    let started = Instant::now();
    let (mut flow_base, mut local_at_flow) = (0u64, 0u64);
    let mut rate_window = (Instant::now(), 0u64);
    let mut actions = vec![0usize; n];
    // Broadcasts may be dropped on a congested or cut link (weights are latest-wins and sent
    // with congestion control Drop, so a stalled actor never stalls the learner); without a
    // new broadcast for this long the actor asks for the latest, without waiting for it.
    let mut weights_checked = (Instant::now(), 0u64);

    while !shutdown.load(Ordering::SeqCst) && (max_steps == 0 || status.env_steps < max_steps) {
        // 1. New weights, if any (never waits).
        let fresh = slot.lock().ok().and_then(|mut s| {
            status.weights_received = s.received;
            status.rejected_weights = s.rejected;
            s.latest.take()
        });
        if status.weights_received != weights_checked.1 {
            weights_checked = (Instant::now(), status.weights_received);
        } else if weights_checked.0.elapsed() > WEIGHTS_REFRESH {
            weights_checked.0 = Instant::now();
            let store = refresh_weights.clone();
            let asked = session
                .get(keys.weights())
                .timeout(Duration::from_secs(2))
                .callback(move |reply| {
                    if let Ok(sample) = reply.result() {
                        store(&sample.payload().to_bytes());
                    }
                })
                .wait();
            if let Err(e) = asked {
                tracing::debug!(error = %e, "weights query failed");
            }
        }
        if let Some((v, bytes, k)) = fresh {
            match QPolicy::from_bytes(&bytes, k as usize) {
                Ok(p) if p.num_actions() == num_actions && v >= version => {
                    policy = Some(p);
                    version = v;
                }
                Ok(_) => status.rejected_weights += 1,
                Err(e) => {
                    status.rejected_weights += 1;
                    tracing::warn!(error = %e, version = v, "weights do not fit the Q-network");
                }
            }
        }

        // 2. The replay service's pace and the global step count.
        let replay_alive = replays_alive.load(Ordering::SeqCst) > 0;
        let current_flow = flow.lock().ok().and_then(|f| f.clone());
        if let Some((f, at)) = &current_flow
            && at.elapsed() < FLOW_STALE
        {
            if f.env_steps != flow_base {
                flow_base = f.env_steps;
                local_at_flow = status.env_steps;
            }
            if f.insert_blocked && replay_alive {
                let t = Instant::now();
                std::thread::sleep(Duration::from_millis(2));
                status.paused_for_replay_ms += t.elapsed().as_millis() as u64;
                publish_status(&mut presence, &mut status, false);
                continue;
            }
        }
        let global = flow_base + (status.env_steps - local_at_flow);
        status.global_env_steps = global;
        let epsilon = fixed_epsilon.unwrap_or_else(|| schedule.at(global));
        status.epsilon = epsilon;

        // 3. ε-greedy actions.
        let flat: Vec<f32> = latents.iter().flatten().copied().collect();
        let greedy = policy.as_ref().map(|p| p.greedy(&flat, n));
        for (i, a) in actions.iter_mut().enumerate() {
            *a = match &greedy {
                Some(g) if rng.f64() >= epsilon => g[i],
                _ => rng.below(num_actions as u64) as usize,
            };
        }

        // 4. Step, encode the new frames.
        let infos: Vec<StepInfo> = env.step(&actions)?.to_vec();
        let next: Vec<Latent> = to_latents(&encoder.encode(env.rgb_batch(), n));
        status.env_steps += n as u64;

        // 5. Transitions, episode ends, resets.
        let mut resets = Vec::new();
        for i in 0..n {
            let info = &infos[i];
            stats[i].add(info);
            let bonus = novelty.as_mut().map_or(0.0, |n| n.visit(&next[i]));
            let t = Transition {
                state: latents[i],
                action: actions[i] as u8,
                reward: info.reward + bonus,
                next_state: next[i],
                done: info.terminated,
                bootstrap_steps: 1,
                actor: id,
                episode: stats[i].episode,
                step: info.step - 1,
                policy_version: version,
            };
            outgoing.extend(nsteps[i].push(t, info.done()));
            if info.done() {
                let s = &stats[i];
                let success = is_success(info, &cfg.sim);
                let scen = env.episode(i).scenario;
                let summary = EpisodeSummary {
                    v: JSON_VERSION,
                    actor: id,
                    env: i,
                    episode: s.episode,
                    track: scen.track.to_string(),
                    weather: scen.weather.to_string(),
                    seed: scen.seed,
                    ret: s.ret,
                    length: s.steps,
                    crashed: info.crashed,
                    success,
                    mean_l: s.sum_l / s.steps.max(1) as f64,
                    mean_r: s.sum_r / s.steps.max(1) as f64,
                    own_lane_fraction: s.in_lane as f64 / s.steps.max(1) as f64,
                    mean_abs_dsteer: s.sum_dsteer / (s.steps.max(2) - 1) as f64,
                    epsilon,
                    policy_version: version,
                    env_steps: global,
                    t_ms: unix_ms(),
                };
                if let Ok(body) = serde_json::to_vec(&summary)
                    && let Err(e) = session
                        .put(&episode_key, body)
                        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                        .wait()
                {
                    tracing::debug!(error = %e, "episode summary not published");
                }
                status.episodes += 1;
                recent.push_back((success, s.ret));
                if recent.len() > 100 {
                    recent.pop_front();
                }
                let k = next_episode[i];
                next_episode[i] += 1;
                stats[i] = EpisodeStats::new(actor_episode(id, i, k));
                resets.push((i, scenario(i, k)));
            }
        }
        latents = next;
        if !resets.is_empty() {
            env.reset(&resets)?;
            let idx: Vec<usize> = resets.iter().map(|r| r.0).collect();
            let mut rgb = Vec::with_capacity(idx.len() * latentdrive_sim::RGB_BYTES);
            for &i in &idx {
                rgb.extend_from_slice(env.rgb(i));
            }
            let fresh = to_latents(&encoder.encode(&rgb, idx.len()));
            for (k, &i) in idx.iter().enumerate() {
                latents[i] = fresh[k];
            }
        }

        // 6. Publish.
        while outgoing.len() >= cfg.actor.publish_batch {
            let rest = outgoing.split_off(cfg.actor.publish_batch);
            let bytes = wire::encode_transitions(id, sequence, &outgoing);
            status.transitions_sent += outgoing.len() as u64;
            sequence += 1;
            outgoing = rest;
            outbox.push_back(bytes);
            if outbox.len() > OUTBOX_BATCHES {
                outbox.pop_front();
                status.dropped_batches += 1;
            }
        }
        status.replay_alive = replay_alive;
        if replay_alive {
            while let Some(bytes) = outbox.pop_front() {
                if let Err(e) = publisher.put(bytes).wait() {
                    tracing::warn!(error = %e, "publishing transitions failed");
                    break;
                }
                status.batches_sent += 1;
            }
        }
        status.outbox_batches = outbox.len();

        // 7. Status.
        if rate_window.0.elapsed() >= Duration::from_secs(2) {
            status.steps_per_sec =
                (status.env_steps - rate_window.1) as f64 / rate_window.0.elapsed().as_secs_f64();
            rate_window = (Instant::now(), status.env_steps);
        }
        status.policy_version = version;
        status.recent_success_rate =
            recent.iter().filter(|r| r.0).count() as f64 / recent.len().max(1) as f64;
        status.recent_return = recent.iter().map(|r| r.1).sum::<f64>() / recent.len().max(1) as f64;
        publish_status(&mut presence, &mut status, false);
    }
    // Whatever is complete goes out before leaving (a killed actor loses only its last batch).
    if !outgoing.is_empty() {
        outbox.push_back(wire::encode_transitions(id, sequence, &outgoing));
        status.transitions_sent += outgoing.len() as u64;
    }
    if replays_alive.load(Ordering::SeqCst) > 0 {
        while let Some(bytes) = outbox.pop_front() {
            if publisher.put(bytes).wait().is_ok() {
                status.batches_sent += 1;
            }
        }
    }
    status.outbox_batches = outbox.len();
    status.steps_per_sec = status.env_steps as f64 / started.elapsed().as_secs_f64().max(1e-9);
    publish_status(&mut presence, &mut status, true);
    Ok(status)
}

fn publish_status(presence: &mut Presence, status: &mut ActorStatus, force: bool) {
    status.t_ms = unix_ms();
    presence.publish(status, Duration::from_secs(1), force);
}

/// A globally distinct episode id: actor, env and the env's episode counter.
fn actor_episode(actor: u32, env: usize, k: u64) -> u64 {
    ((actor as u64) << 48) | ((env as u64 & 0xFFFF) << 32) | (k & 0xFFFF_FFFF)
}

fn to_latents(flat: &[f32]) -> Vec<Latent> {
    flat.chunks_exact(LATENT_DIM)
        .map(|c| {
            let mut l = [0f32; LATENT_DIM];
            l.copy_from_slice(c);
            l
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_seeds_are_distinct_and_below_evaluation_seeds() {
        let mut seen = std::collections::HashSet::new();
        for actor in 0..4 {
            for env in 0..8 {
                for k in 0..50 {
                    let s = episode_seed(3, actor, env, k);
                    assert!(s < 500_000);
                    seen.insert(s);
                }
            }
        }
        assert!(seen.len() > 1550, "{}", seen.len());
        assert_eq!(episode_seed(3, 1, 2, 7), episode_seed(3, 1, 2, 7));
    }
}
