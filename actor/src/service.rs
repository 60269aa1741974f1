//! The actor process: the zenoh shell around [`crate::agent`]. N environments and the encoder
//! produce latents; the agent chooses ε-greedy actions with the newest weights and turns steps
//! into transitions; this module brings the weights in and sends the transitions, episode
//! summaries and status out.
//!
//! The environment loop never waits on the network: weights arrive through a subscriber
//! callback into a slot the loop looks at once per step; transitions are published with
//! congestion control `Block` while a replay service is alive, and held in a bounded outbox
//! while none is (so a restarted replay service receives them). At least once (the default),
//! the outbox also keeps what was sent until the replay service's acknowledgements
//! (`replay/acks`, into a slot like the weights) say it is durable, sends within a window, and
//! a full outbox pauses the loop while a replay service is alive.

use crate::agent::{Agent, Ended, Moment};
use crate::explore::{LinearEpsilon, ape_x_epsilon};
use crate::outbox::{AckPolicy, Outbox};
use crate::world::World;
use latentdrive_common::config::{Config, Delivery};
use latentdrive_common::keys::{Keys, Role};
use latentdrive_common::messages::{self, Flow};
use latentdrive_common::net::{self, Clock, NetError, Presence, unix_ms};
use latentdrive_common::status::ActorStatus;
use latentdrive_common::transition::Latent;
use latentdrive_common::wire::{self, Limits, Message};
use latentdrive_perception::LatentEncoder;
use latentdrive_policy::QPolicy;
use latentdrive_sim::Gpu;
use std::collections::BTreeSet;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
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

/// Without a weights broadcast for this long, the actor queries the latest.
const WEIGHTS_REFRESH: Duration = Duration::from_secs(5);
/// A flow signal older than this is ignored, and the replay service counts as unreachable.
const FLOW_STALE: Duration = Duration::from_secs(1);
/// How long the loop sleeps while the replay service holds inserts back.
const PAUSE: Duration = Duration::from_millis(2);
/// At least once, how long a leaving actor waits for its last messages to be durable.
const LEAVING: Duration = Duration::from_secs(5);

/// How one actor runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActorOptions {
    /// Its id: in keys, sequence numbers, episode ids and seeds.
    pub id: u32,
    /// Actor processes of the run (Ape-X's per-actor ε spreads over them).
    pub actors: usize,
    /// Stop after this many of its own environment steps (0: no limit).
    pub max_steps: u64,
}

/// Runs an actor until `shutdown` is set or `opts.max_steps` environment steps are taken.
pub fn run(
    cfg: &Config,
    opts: ActorOptions,
    shutdown: Arc<AtomicBool>,
) -> Result<ActorStatus, ActorError> {
    let encoder = load_encoder(cfg)?;
    let mut links = Links::open(cfg, opts.id)?;
    let mut agent = Agent::new(cfg, opts.id);
    let mut world = World::new(cfg, &agent.first_scenarios(), encoder, Gpu::new()?)?;
    agent.start(world.latents_now());
    let epsilon = Exploration::new(cfg, opts);
    let mut outbox = new_outbox(cfg, opts.id);
    let mut status = ActorStatus::new(opts.id, agent.len());
    let (mut policy, mut version) = (None::<QPolicy>, 0u64);
    let mut rate = (Instant::now(), 0u64);
    let started = Instant::now();
    // The step's buffers, kept: the loop allocates nothing while no episode ends.
    let mut next: Vec<Latent> = Vec::with_capacity(agent.len());
    let (mut transitions, mut ended) = (Vec::new(), Vec::new());

    while !shutdown.load(Ordering::SeqCst)
        && (opts.max_steps == 0 || status.env_steps < opts.max_steps)
    {
        let mut clock = Clock::start();
        if let Some((v, p)) = links.new_weights(&mut status, version) {
            (policy, version) = (Some(p), v);
        }
        let (global, blocked) = links.pace.global_steps(status.env_steps);
        // At least once, a full outbox waits for the replay service instead of dropping.
        let full = outbox.is_full() && links.pace.replay_alive();
        if blocked || full {
            status.batches_sent += links.deliver(&mut outbox);
            std::thread::sleep(PAUSE);
            status.paused_for_replay_ms += PAUSE.as_millis() as u64;
            clock.lap(&mut status.time.paused_ms);
            links.publish_status(&mut status, false);
            continue;
        }
        status.global_env_steps = global;
        status.epsilon = epsilon.at(global);
        let actions = agent.act(policy.as_ref(), status.epsilon);
        clock.lap(&mut status.time.act_ms);
        world.step_and_encode(actions, &mut next, &mut clock, &mut status.time)?;
        status.env_steps += agent.len() as u64;
        transitions.clear();
        ended.clear();
        agent.observe_into(
            &world.infos,
            &mut next,
            version,
            &mut transitions,
            &mut ended,
        );
        outbox.extend(transitions.drain(..));
        clock.lap(&mut status.time.act_ms);
        if !ended.is_empty() {
            links.episodes(&ended, &world, version, &mut status);
            world.restart(&ended, &mut agent, &mut clock, &mut status.time)?;
        }
        status.replay_alive = links.pace.replay_alive();
        status.rejected_flow = links.pace.rejected.load(Ordering::Relaxed);
        status.rejected_acks = links.acks.rejected.load(Ordering::Relaxed);
        status.batches_sent += links.deliver(&mut outbox);
        update_status(&mut status, &agent, &outbox, version, &mut rate);
        links.publish_status(&mut status, false);
        clock.lap(&mut status.time.publish_ms);
        status.time.total_ms = started.elapsed().as_secs_f64() * 1e3;
    }
    status.batches_sent += links.leave(&mut outbox);
    update_status(&mut status, &agent, &outbox, version, &mut rate);
    status.steps_per_sec = status.env_steps as f64 / started.elapsed().as_secs_f64().max(1e-9);
    links.publish_status(&mut status, true);
    Ok(status)
}

/// The outbox `[actor]` asks for: at least once (acknowledged) or at most once.
pub fn new_outbox(cfg: &Config, id: u32) -> Outbox {
    let a = &cfg.actor;
    match a.delivery {
        Delivery::AtMostOnce => Outbox::new(id, a.publish_batch, a.outbox_batches, unix_ms()),
        Delivery::AtLeastOnce => Outbox::acknowledged(
            id,
            a.publish_batch,
            a.outbox_batches,
            unix_ms(),
            AckPolicy {
                window: a.window_batches,
                resend_after: Duration::from_millis(a.resend_after_ms),
            },
            Instant::now(),
        ),
    }
}

fn load_encoder(cfg: &Config) -> Result<LatentEncoder, ActorError> {
    let dir = Path::new(&cfg.actor.encoder);
    LatentEncoder::load(dir).map_err(|e| ActorError::Encoder {
        path: dir.display().to_string(),
        reason: e.to_string(),
    })
}

/// The actor's zenoh traffic: its presence, the weights coming in, the replay service's pace,
/// and the transitions and episode summaries going out.
struct Links {
    session: zenoh::Session,
    keys: Keys,
    presence: Presence,
    weights: WeightsIn,
    pace: Pace,
    acks: AcksIn,
    publisher: zenoh::pubsub::Publisher<'static>,
    episodes_key: String,
}

impl Links {
    fn open(cfg: &Config, id: u32) -> Result<Links, ActorError> {
        let keys =
            Keys::new(&cfg.run.name).ok_or_else(|| ActorError::RunName(cfg.run.name.clone()))?;
        let session = net::open(&cfg.net)?;
        let presence = Presence::declare(&session, &keys, Role::Actor, &id.to_string())?;
        let weights = WeightsIn::subscribe(&session, &keys, cfg.sim.actions.len())?;
        let pace = Pace::follow(&session, &keys)?;
        let acks = AcksIn::subscribe(&session, &keys, id)?;
        let publisher = session
            .declare_publisher(keys.transitions(id))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(zerr)?;
        Ok(Links {
            episodes_key: keys.episodes(id),
            session,
            keys,
            presence,
            weights,
            pace,
            acks,
            publisher,
        })
    }

    fn new_weights(&mut self, status: &mut ActorStatus, version: u64) -> Option<(u64, QPolicy)> {
        self.weights
            .poll(&self.session, &self.keys, status, version)
    }

    /// Hands the outbox the acknowledgements that came, and publishes its messages while a
    /// replay service is alive; returns how many went.
    fn deliver(&self, outbox: &mut Outbox) -> u64 {
        let now = Instant::now();
        if let Some((replay, ack)) = self.acks.take() {
            outbox.on_ack(replay, ack, now);
        }
        if !self.pace.replay_alive() {
            return 0;
        }
        // (Only while a replay service is there: a cut is not a reason to go back each second.)
        outbox.tick(now);
        match outbox.send(now, |bytes| self.publisher.put(bytes.to_vec()).wait()) {
            Ok(n) => n,
            Err(e) => {
                tracing::warn!(error = %e, "publishing transitions failed");
                0
            }
        }
    }

    /// Sends whatever is complete before leaving (a killed actor loses only its last batch)
    /// and, at least once, waits until it is durable, for at most [`LEAVING`]; returns how many
    /// messages went.
    fn leave(&self, outbox: &mut Outbox) -> u64 {
        outbox.flush();
        let (leaving, mut sent) = (Instant::now(), 0);
        loop {
            sent += self.deliver(outbox);
            if outbox.is_empty() || leaving.elapsed() >= LEAVING || !self.pace.replay_alive() {
                return sent;
            }
            std::thread::sleep(PAUSE);
        }
    }

    /// Publishes the summaries of the episodes that ended (the envs not reset yet) and counts
    /// them.
    fn episodes(&self, ended: &[Ended], world: &World, version: u64, status: &mut ActorStatus) {
        let moment = Moment {
            epsilon: status.epsilon,
            policy_version: version,
            env_steps: status.global_env_steps,
            t_ms: unix_ms(),
        };
        for e in ended {
            let scenario = &world.episode(e.env).scenario;
            self.episode(&e.summary(status.id, scenario, moment));
        }
        status.episodes += ended.len() as u64;
    }

    fn episode(&self, summary: &latentdrive_common::messages::EpisodeSummary) {
        if let Ok(body) = serde_json::to_vec(summary)
            && let Err(e) = self
                .session
                .put(&self.episodes_key, body)
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .wait()
        {
            tracing::debug!(error = %e, "episode summary not published");
        }
    }

    fn publish_status(&mut self, status: &mut ActorStatus, force: bool) {
        status.t_ms = unix_ms();
        self.presence.publish(status, Duration::from_secs(1), force);
    }
}

fn update_status(
    status: &mut ActorStatus,
    agent: &Agent,
    outbox: &Outbox,
    version: u64,
    rate: &mut (Instant, u64),
) {
    if rate.0.elapsed() >= Duration::from_secs(2) {
        status.steps_per_sec = (status.env_steps - rate.1) as f64 / rate.0.elapsed().as_secs_f64();
        *rate = (Instant::now(), status.env_steps);
    }
    status.policy_version = version;
    status.recent_success_rate = agent.recent_success_rate();
    status.recent_return = agent.recent_return();
    status.transitions_sent = outbox.transitions;
    status.outbox_batches = outbox.len();
    status.unacked_batches = outbox.in_flight() as usize;
    status.resends = outbox.resends;
    status.dropped_batches = outbox.dropped;
}

/// The paper's linear ε decay over the global step count, or Ape-X's constant per-actor ε.
struct Exploration {
    schedule: LinearEpsilon,
    fixed: Option<f64>,
}

impl Exploration {
    fn new(cfg: &Config, opts: ActorOptions) -> Exploration {
        let a = &cfg.actor;
        Exploration {
            schedule: LinearEpsilon {
                start: a.epsilon_start,
                end: a.epsilon_end,
                decay_steps: a.epsilon_decay_steps,
            },
            fixed: a.per_actor_epsilon.then(|| {
                ape_x_epsilon(
                    a.per_actor_epsilon_base,
                    opts.id as usize,
                    opts.actors.max(1),
                )
            }),
        }
    }

    fn at(&self, global_steps: u64) -> f64 {
        self.fixed.unwrap_or_else(|| self.schedule.at(global_steps))
    }
}

/// The latest weights a subscriber has seen, for the loop to pick up.
#[derive(Default)]
struct WeightsSlot {
    latest: Option<(u64, Vec<u8>, u8)>,
    received: u64,
    rejected: u64,
}

type Store = Arc<dyn Fn(&[u8]) + Send + Sync>;

/// Weights from the learner: broadcasts into a slot, a query at start (a late joiner starts at
/// once) and whenever no broadcast came for [`WEIGHTS_REFRESH`] (broadcasts go out with
/// congestion control Drop, so a stalled actor never stalls the learner, and may be missed).
struct WeightsIn {
    slot: Arc<Mutex<WeightsSlot>>,
    store: Store,
    num_actions: usize,
    checked: (Instant, u64),
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl WeightsIn {
    fn subscribe(
        session: &zenoh::Session,
        keys: &Keys,
        num_actions: usize,
    ) -> Result<WeightsIn, ActorError> {
        let slot = Arc::new(Mutex::new(WeightsSlot::default()));
        let limits = Limits {
            num_actions: num_actions as u8,
            ..Limits::default()
        };
        let into = slot.clone();
        let store: Store = Arc::new(move |bytes: &[u8]| keep_weights(&into, bytes, &limits));
        let on_sample = store.clone();
        let sub = session
            .declare_subscriber(keys.weights())
            .callback(move |sample| on_sample(&sample.payload().to_bytes()))
            .wait()
            .map_err(zerr)?;
        let weights = WeightsIn {
            slot,
            store,
            num_actions,
            checked: (Instant::now(), 0),
            _sub: sub,
        };
        weights.ask(session, keys);
        Ok(weights)
    }

    /// Queries the latest weights; the answer lands in the slot.
    fn ask(&self, session: &zenoh::Session, keys: &Keys) {
        let store = self.store.clone();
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

    /// Newer weights than `version`, if the slot has them and they fit (never waits).
    fn poll(
        &mut self,
        session: &zenoh::Session,
        keys: &Keys,
        status: &mut ActorStatus,
        version: u64,
    ) -> Option<(u64, QPolicy)> {
        let fresh = self.slot.lock().ok().and_then(|mut s| {
            status.weights_received = s.received;
            status.rejected_weights = s.rejected;
            s.latest.take()
        });
        if status.weights_received != self.checked.1 {
            self.checked = (Instant::now(), status.weights_received);
        } else if self.checked.0.elapsed() > WEIGHTS_REFRESH {
            self.checked.0 = Instant::now();
            self.ask(session, keys);
        }
        let (v, bytes, k) = fresh?;
        match QPolicy::from_any_bytes(&bytes, k as usize) {
            Ok(p) if p.num_actions() == self.num_actions && v >= version => Some((v, p)),
            Ok(_) => {
                status.rejected_weights += 1;
                None
            }
            Err(e) => {
                status.rejected_weights += 1;
                tracing::warn!(error = %e, version = v, "weights do not fit the Q-network");
                None
            }
        }
    }
}

/// Keeps a weights message in the slot if it is newer than what is there.
fn keep_weights(slot: &Mutex<WeightsSlot>, bytes: &[u8], limits: &Limits) {
    let Ok(mut s) = slot.lock() else { return };
    match wire::decode(bytes, limits) {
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

/// The newest acknowledgement: the replay service's incarnation and, if it had one for this
/// actor, its (received, durable) sequence numbers.
pub type AckSeen = (u64, Option<(u64, u64)>);

/// The replay service's acknowledgements (`replay/acks`) of this actor's messages, into a slot
/// the loop takes once per step.
pub struct AcksIn {
    slot: Arc<Mutex<Option<AckSeen>>>,
    /// Acknowledgement messages that did not decode.
    pub rejected: Arc<AtomicU64>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl AcksIn {
    /// Follows the acknowledgements of actor `id`'s messages.
    pub fn subscribe(session: &zenoh::Session, keys: &Keys, id: u32) -> Result<AcksIn, ActorError> {
        let slot: Arc<Mutex<Option<AckSeen>>> = Arc::new(Mutex::new(None));
        let into = slot.clone();
        let rejected = Arc::new(AtomicU64::new(0));
        let count_rejected = rejected.clone();
        let sub = session
            .declare_subscriber(keys.replay_acks())
            .callback(move |sample| {
                match wire::decode_acks(&sample.payload().to_bytes(), &Limits::default()) {
                    Ok((_, batch)) => {
                        let mine = batch
                            .acks
                            .iter()
                            .find(|a| a.actor == id)
                            .map(|a| (a.received, a.durable));
                        if let Ok(mut s) = into.lock() {
                            *s = Some(newer_ack(s.take(), (batch.incarnation, mine)));
                        }
                    }
                    Err(e) => {
                        count_rejected.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(error = %e, "rejected an acknowledgement message");
                    }
                }
            })
            .wait()
            .map_err(zerr)?;
        Ok(AcksIn {
            slot,
            rejected,
            _sub: sub,
        })
    }

    /// The newest acknowledgement since the last call: the replay service's incarnation and
    /// this actor's (received, durable), for [`Outbox::on_ack`].
    pub fn take(&self) -> Option<AckSeen> {
        self.slot.lock().ok().and_then(|mut s| s.take())
    }
}

/// What the slot keeps when `new` comes on top of `old`: the new incarnation, and this actor's
/// figures from the newer message that has them.
fn newer_ack(old: Option<AckSeen>, new: AckSeen) -> AckSeen {
    match (old, new) {
        (Some((inc, Some(mine))), (new_inc, None)) if inc == new_inc => (inc, Some(mine)),
        (_, new) => new,
    }
}

/// The replay service's pace signal (`replay/flow`) and whether one is alive (liveliness).
struct Pace {
    flow: Arc<Mutex<Option<(Flow, Instant)>>>,
    /// The replay services' liveliness tokens seen (a set: a token can be announced twice,
    /// by the history query and live, and a count would then never fall back to zero).
    alive: Arc<Mutex<BTreeSet<String>>>,
    /// The global count as this actor estimates it.
    global: Mutex<GlobalSteps>,
    /// Flow messages that did not parse.
    rejected: Arc<AtomicU64>,
    _flow: zenoh::pubsub::Subscriber<()>,
    _alive: zenoh::pubsub::Subscriber<()>,
}

impl Pace {
    fn follow(session: &zenoh::Session, keys: &Keys) -> Result<Pace, ActorError> {
        let flow: Arc<Mutex<Option<(Flow, Instant)>>> = Arc::new(Mutex::new(None));
        let into = flow.clone();
        let rejected = Arc::new(AtomicU64::new(0));
        let count_rejected = rejected.clone();
        let flow_sub = session
            .declare_subscriber(keys.replay_flow())
            .callback(
                move |sample| match messages::parse::<Flow>(&sample.payload().to_bytes()) {
                    Ok(f) => {
                        if let Ok(mut l) = into.lock() {
                            *l = Some((f, Instant::now()));
                        }
                    }
                    Err(e) => {
                        count_rejected.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(error = %e, "rejected a flow message");
                    }
                },
            )
            .wait()
            .map_err(zerr)?;
        let alive = Arc::new(Mutex::new(BTreeSet::new()));
        let tokens = alive.clone();
        let alive_sub = session
            .liveliness()
            .declare_subscriber(keys.alive_all(Some(Role::Replay)))
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str().to_string();
                let Ok(mut tokens) = tokens.lock() else {
                    return;
                };
                match sample.kind() {
                    zenoh::sample::SampleKind::Put => tokens.insert(key),
                    zenoh::sample::SampleKind::Delete => tokens.remove(&key),
                };
            })
            .wait()
            .map_err(zerr)?;
        Ok(Pace {
            flow,
            alive,
            global: Mutex::new(GlobalSteps::default()),
            rejected,
            _flow: flow_sub,
            _alive: alive_sub,
        })
    }

    /// Whether a replay service is reachable: its liveliness token is there and its pace
    /// signal (every 100 ms) was heard within [`FLOW_STALE`]. The token alone is not enough:
    /// when the link between two routers is cut, zenoh (1.10) did not withdraw the far side's
    /// tokens from this side's clients, and batches went on being published into the void
    /// (`tests/two_routers.rs`).
    fn replay_alive(&self) -> bool {
        let token = self.alive.lock().is_ok_and(|t| !t.is_empty());
        let heard = self
            .flow
            .lock()
            .ok()
            .and_then(|f| f.as_ref().map(|(_, at)| at.elapsed() < FLOW_STALE));
        token && heard == Some(true)
    }

    /// The global environment-step count (the last flow signal's plus this actor's steps
    /// since), and whether the replay service asks inserts to wait.
    fn global_steps(&self, local: u64) -> (u64, bool) {
        let current = self.flow.lock().ok().and_then(|f| f.clone());
        let Ok(mut global) = self.global.lock() else {
            return (local, false);
        };
        let mut blocked = false;
        let mut heard = None;
        if let Some((f, at)) = current
            && at.elapsed() < FLOW_STALE
        {
            heard = Some(f.env_steps);
            blocked = f.insert_blocked && self.replay_alive();
        }
        (global.at(heard, local), blocked)
    }
}

/// The global environment-step count an actor acts on: the last flow signal's count plus its
/// own steps since, never less than it said before. The flow counts the transitions the
/// replay service has inserted, so a new signal can be behind this actor's own steps still on
/// their way (gathering, in flight, held back for the rate limiter); without the floor, ε and
/// the episodes' step counts would go back by that much.
#[derive(Debug, Default)]
struct GlobalSteps {
    flow: u64,
    local_at_flow: u64,
    said: u64,
}

impl GlobalSteps {
    fn at(&mut self, heard: Option<u64>, local: u64) -> u64 {
        if let Some(f) = heard
            && f != self.flow
        {
            (self.flow, self.local_at_flow) = (f, local);
        }
        self.said = self.said.max(self.flow + (local - self.local_at_flow));
        self.said
    }
}

#[cfg(test)]
mod tests {
    use super::GlobalSteps;

    #[test]
    fn the_global_count_follows_the_flow_and_never_goes_back() {
        let mut g = GlobalSteps::default();
        // No signal yet: the actor's own steps.
        assert_eq!(g.at(None, 64), 64);
        // The replay service has inserted 1 000 (other actors' too): 1 000 plus steps since.
        assert_eq!(g.at(Some(1000), 128), 1000);
        assert_eq!(g.at(Some(1000), 192), 1064);
        // A signal that counts less than the estimate would (this actor's last steps are
        // still on their way): the count holds instead of going back, then follows the new
        // signal once it is past.
        assert_eq!(g.at(Some(1040), 256), 1064);
        assert_eq!(g.at(Some(1040), 280), 1064);
        assert_eq!(g.at(Some(1040), 320), 1104);
        // A signal ahead of the estimate (others' steps): taken at once.
        assert_eq!(g.at(Some(5000), 464), 5000);
        assert_eq!(g.at(None, 528), 5064);
    }
}
