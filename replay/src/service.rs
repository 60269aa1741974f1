//! The replay service on zenoh: subscribes to every actor's transitions and to the learner's
//! priority updates, answers sample queries, publishes its flow signal and status.
//!
//! Zenoh callbacks only forward messages into a channel; one thread owns the table, so the
//! table needs no lock and every decision (insert, hold back, sample) is made in one place.

use crate::ingest::{Accepted, Ingest};
use crate::persist::PersistError;
use latentdrive_common::config::Config;
use latentdrive_common::keys::{Keys, Role};
use latentdrive_common::layout::RunDir;
use latentdrive_common::messages::{Flow, JSON_VERSION};
use latentdrive_common::net::{self, NetError, Presence, unix_ms};
use latentdrive_common::wire::{self, Limits, Message, SampleBatch};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error(transparent)]
    Persist(#[from] PersistError),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("invalid run name `{0}`")]
    RunName(String),
    #[error("cannot start the sample reply thread: {0}")]
    Thread(std::io::Error),
}

fn zerr(e: impl std::fmt::Display) -> ReplayError {
    ReplayError::Zenoh(e.to_string())
}

/// How long a sample query may wait for the rate limiter before it is dropped unanswered (the
/// learner asks again).
const QUERY_PATIENCE: Duration = Duration::from_secs(5);
const FLOW_PERIOD: Duration = Duration::from_millis(100);
/// Every actor's acknowledgement goes out this often even when nothing moved, so that an actor
/// whose ack was lost, or that joined after a restart, hears where it stands.
const ACK_ALL_PERIOD: Duration = Duration::from_secs(1);
/// Most messages waiting for the serving loop (batches, priority updates, sample queries);
/// at the default batch of 64 transitions, about 140 MB.
pub const EVENT_QUEUE: usize = 4096;
/// A loop iteration this long is logged as a stall (queries wait meanwhile).
const SLOW: Duration = Duration::from_secs(2);

enum Event {
    Transitions(Vec<u8>),
    Priorities(Vec<u8>),
    Sample(zenoh::query::Query),
    /// A sample reply went out: room for the next (wakes the serving loop at once).
    Replied,
}

pub use latentdrive_common::status::ReplayStatus;

/// Resident memory of this process, bytes (0 where /proc is not there).
pub fn resident_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| {
            s.split_whitespace()
                .nth(1)
                .and_then(|p| p.parse::<u64>().ok())
        })
        .map_or(0, |pages| pages * 4096)
}

/// Where the replay service keeps its table: `<run dir>/replay`.
pub fn replay_dir(cfg: &Config) -> PathBuf {
    RunDir::new(&cfg.run.dir).replay()
}

/// Runs the replay service until `shutdown` is set.
pub fn run(cfg: &Config, id: &str, shutdown: Arc<AtomicBool>) -> Result<ReplayStatus, ReplayError> {
    let keys =
        Keys::new(&cfg.run.name).ok_or_else(|| ReplayError::RunName(cfg.run.name.clone()))?;
    let num_actions = cfg.sim.actions.len() as u8;
    let dir = replay_dir(cfg);
    let mut ingest = Ingest::open(&cfg.replay, num_actions, Some(&dir))?;
    tracing::info!(size = ingest.table.len(), accepted = ingest.accepted_transitions(), dir = %dir.display(), "replay table ready");
    let (enqueue, inbox) = queue();
    let wake = enqueue.tx.clone();
    let mut links = Links::open(cfg, &keys, id, enqueue)?;
    let limits = Limits {
        num_actions,
        ..Limits::default()
    };
    let mut queries = Queries::new(&links.sample_key, wake)?;
    let mut last_flow = Instant::now() - FLOW_PERIOD;
    let snapshot_every =
        Duration::try_from_secs_f64(cfg.replay.snapshot_every_s).unwrap_or(Duration::MAX);
    let mut rates = Rates::start(&ingest);
    let mut last_ack_all = Instant::now();

    let mut iteration = Instant::now();
    while !shutdown.load(Ordering::SeqCst) {
        let stalled = iteration.elapsed();
        iteration = Instant::now();
        if stalled >= SLOW {
            tracing::warn!(
                seconds = stalled.as_secs_f64(),
                waiting = queries.waiting.len(),
                "the serving loop stalled"
            );
        }
        inbox.take(|event| handle(event, &mut ingest, &mut queries, &limits))?;
        ingest.drain_pending()?;
        let overflowed = inbox.overflowed();
        if overflowed > 0 {
            tracing::warn!(
                dropped = overflowed,
                "the serving loop fell behind: messages dropped"
            );
            ingest.wire.reject_many("queue_full", overflowed);
        }
        queries.serve(&mut ingest);
        // Sampling may have released held-back inserts.
        ingest.drain_pending()?;
        let all = last_ack_all.elapsed() >= ACK_ALL_PERIOD;
        if all {
            last_ack_all = Instant::now();
        }
        links.publish_acks(&mut ingest, all);
        if last_flow.elapsed() >= FLOW_PERIOD {
            last_flow = Instant::now();
            links.publish_flow(&ingest);
        }
        // Written on a thread of its own: this pauses only to copy the table.
        ingest.snapshot_tick(snapshot_every);
        if rates.tick(&ingest) {
            let status = build_status(id, &ingest, &queries, &rates);
            links.presence.publish(&status, Duration::ZERO, true);
        }
    }
    ingest.snapshot()?;
    let status = build_status(id, &ingest, &queries, &rates);
    links.presence.publish(&status, Duration::ZERO, true);
    Ok(status)
}

/// The callbacks' end of the serving loop's queue. Bounded: while the serving loop is behind,
/// what does not fit is dropped and counted (`queue_full`); a dropped batch shows as missing at
/// its actor, a dropped query is asked again by the learner.
#[derive(Clone)]
struct Enqueue {
    tx: mpsc::SyncSender<Event>,
    overflow: Arc<AtomicU64>,
}

impl Enqueue {
    /// Enqueues `event`, or counts it as dropped: a callback never waits.
    fn send(&self, event: Event) {
        if self.tx.try_send(event).is_err() {
            self.overflow.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The serving loop's end of the queue.
struct Inbox {
    rx: mpsc::Receiver<Event>,
    overflow: Arc<AtomicU64>,
}

/// A queue of [`EVENT_QUEUE`] messages from the zenoh callbacks to the serving loop.
fn queue() -> (Enqueue, Inbox) {
    let (tx, rx) = mpsc::sync_channel::<Event>(EVENT_QUEUE);
    let overflow = Arc::new(AtomicU64::new(0));
    let enqueue = Enqueue {
        tx,
        overflow: overflow.clone(),
    };
    (enqueue, Inbox { rx, overflow })
}

impl Inbox {
    /// Hands `each` every message that is there, waiting at most a few ms for the first.
    fn take(
        &self,
        mut each: impl FnMut(Event) -> Result<(), ReplayError>,
    ) -> Result<(), ReplayError> {
        let Ok(first) = self.rx.recv_timeout(Duration::from_millis(5)) else {
            return Ok(());
        };
        each(first)?;
        while let Ok(event) = self.rx.try_recv() {
            each(event)?;
        }
        Ok(())
    }

    /// Messages dropped since the last call because the queue was full.
    fn overflowed(&self) -> u64 {
        self.overflow.swap(0, Ordering::Relaxed)
    }
}

/// One message from the queue, on the thread that owns the table.
fn handle(
    event: Event,
    ingest: &mut Ingest,
    queries: &mut Queries,
    limits: &Limits,
) -> Result<(), ReplayError> {
    match event {
        Event::Transitions(bytes) => {
            if let Accepted::Rejected = ingest.on_transitions(&bytes)? {
                tracing::debug!("transition message rejected");
            }
        }
        Event::Priorities(bytes) => {
            ingest.on_priorities(&bytes);
        }
        Event::Sample(query) => queries.ask(query, ingest, limits),
        Event::Replied => {}
    }
    Ok(())
}

/// The service's zenoh traffic: the subscribers and the queryable that feed the serving loop's
/// queue, the flow signal, the presence (liveliness and status).
struct Links {
    presence: Presence,
    flow: zenoh::pubsub::Publisher<'static>,
    acks: Acks,
    _sampler: zenoh::query::Queryable<()>,
    _priorities: zenoh::pubsub::Subscriber<()>,
    _transitions: zenoh::pubsub::Subscriber<()>,
    sample_key: String,
    _session: zenoh::Session,
}

impl Links {
    fn open(cfg: &Config, keys: &Keys, id: &str, enqueue: Enqueue) -> Result<Links, ReplayError> {
        let session = net::open(&cfg.net)?;
        let transitions = forward(
            &session,
            keys.transitions_all(),
            Event::Transitions,
            enqueue.clone(),
        )?;
        let priorities = forward(
            &session,
            keys.priorities(),
            Event::Priorities,
            enqueue.clone(),
        )?;
        let sampler = session
            .declare_queryable(keys.replay_sample())
            .callback(move |q| enqueue.send(Event::Sample(q)))
            .wait()
            .map_err(zerr)?;
        let flow = session
            .declare_publisher(keys.replay_flow())
            .wait()
            .map_err(zerr)?;
        // Acknowledgements are cumulative, the next supersedes a lost one: a slow actor's link
        // drops them rather than stall the serving loop.
        let acks = session
            .declare_publisher(keys.replay_acks())
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(zerr)?;
        let presence = Presence::declare(&session, keys, Role::Replay, id)?;
        Ok(Links {
            presence,
            flow,
            acks: Acks {
                publisher: acks,
                incarnation: unix_ms(),
                sequence: 0,
            },
            _sampler: sampler,
            _priorities: priorities,
            _transitions: transitions,
            sample_key: keys.replay_sample(),
            _session: session,
        })
    }

    /// The flow signal: accepted transitions (the actors' ε schedule), whether inserts are
    /// held back, the table's size.
    fn publish_flow(&self, ingest: &Ingest) {
        let flow = Flow {
            v: JSON_VERSION,
            env_steps: ingest.accepted_transitions(),
            insert_blocked: ingest.insert_blocked(),
            size: ingest.table.len(),
            t_ms: unix_ms(),
        };
        if let Ok(body) = serde_json::to_vec(&flow) {
            let _ = self
                .flow
                .put(body)
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .wait();
        }
    }
}

/// The acknowledgements' publisher, and this service's incarnation (its start time: an actor
/// that sees it change resends what was not durable).
struct Acks {
    publisher: zenoh::pubsub::Publisher<'static>,
    incarnation: u64,
    sequence: u64,
}

impl Links {
    /// Publishes the acknowledgements owed (every actor's with `all`, and then even when there
    /// is none, so that actors learn this service's incarnation).
    fn publish_acks(&mut self, ingest: &mut Ingest, all: bool) {
        let acks = ingest.take_acks(all);
        if acks.is_empty() && !all {
            return;
        }
        let a = &mut self.acks;
        let message = Message::Acks(wire::AckBatch {
            incarnation: a.incarnation,
            acks,
        });
        let bytes = wire::encode(0, a.sequence, &message);
        a.sequence += 1;
        if let Err(e) = a.publisher.put(bytes).wait() {
            tracing::debug!(error = %e, "acknowledgements not published");
        }
    }
}

/// A subscriber on `key` whose callback only enqueues each message's bytes, as `wrap` makes
/// them an [`Event`].
fn forward(
    session: &zenoh::Session,
    key: String,
    wrap: fn(Vec<u8>) -> Event,
    enqueue: Enqueue,
) -> Result<zenoh::pubsub::Subscriber<()>, ReplayError> {
    session
        .declare_subscriber(key)
        .callback(move |s| enqueue.send(wrap(s.payload().to_bytes().into_owned())))
        .wait()
        .map_err(zerr)
}

/// A sample query waiting for the rate limiter.
struct Waiting {
    since: Instant,
    request_id: u64,
    batch_size: usize,
    query: zenoh::query::Query,
}

/// Sample replies not yet handed to zenoh, at most: past this the serving loop samples no
/// more batches (the queries wait, and expire after [`QUERY_PATIENCE`]) until one is sent.
const REPLIES_IN_FLIGHT: usize = 4;

/// Sends sample replies on a thread of its own. A reply blocks while its asker's link has no
/// room (zenoh's blocking congestion control for replies: a frozen or slow learner); on the
/// serving loop that would stall the table, the ingest, the acknowledgements and the status
/// with it. Here it delays only the replies behind it, and the serving loop, seeing
/// [`REPLIES_IN_FLIGHT`] unsent, stops sampling instead of piling batches up.
struct Replier {
    tx: mpsc::SyncSender<(zenoh::query::Query, Vec<u8>)>,
    in_flight: Arc<AtomicUsize>,
}

impl Replier {
    /// The thread replying on `key`, which wakes the serving loop through `wake` after each.
    fn start(key: String, wake: mpsc::SyncSender<Event>) -> Result<Replier, ReplayError> {
        let (tx, rx) = mpsc::sync_channel::<(zenoh::query::Query, Vec<u8>)>(REPLIES_IN_FLIGHT);
        let in_flight = Arc::new(AtomicUsize::new(0));
        let count = in_flight.clone();
        // Not joined: it ends when the serving loop drops its end, after the replies queued
        // (a reply still blocked then ends with the session).
        std::thread::Builder::new()
            .name("replay-replies".into())
            .spawn(move || {
                for (query, bytes) in rx {
                    if let Err(e) = query.reply(&key, bytes).wait() {
                        tracing::debug!(error = %e, "sample reply failed");
                    }
                    count.fetch_sub(1, Ordering::SeqCst);
                    // Not counted when the queue is full: the loop is busy then anyway.
                    let _ = wake.try_send(Event::Replied);
                }
            })
            .map_err(ReplayError::Thread)?;
        Ok(Replier { tx, in_flight })
    }

    /// Whether another reply can be handed over now.
    fn has_room(&self) -> bool {
        self.in_flight.load(Ordering::SeqCst) < REPLIES_IN_FLIGHT
    }

    /// Hands a reply to the thread (never waits: the caller checked [`Replier::has_room`]).
    fn send(&self, query: zenoh::query::Query, bytes: Vec<u8>) {
        self.in_flight.fetch_add(1, Ordering::SeqCst);
        if let Err(e) = self.tx.try_send((query, bytes)) {
            self.in_flight.fetch_sub(1, Ordering::SeqCst);
            tracing::warn!(error = %e, "a sample reply could not be queued");
        }
    }
}

/// The sample queries waiting, oldest first, and the count of those served and dropped.
struct Queries {
    waiting: VecDeque<Waiting>,
    served: u64,
    dropped: u64,
    /// Of the next batch sent.
    sequence: u64,
    replier: Replier,
}

impl Queries {
    /// A sample query: queued when its request decodes, counted as rejected when not.
    fn ask(&mut self, query: zenoh::query::Query, ingest: &mut Ingest, limits: &Limits) {
        let request = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        match wire::decode(&request, limits) {
            Ok((_, Message::SampleRequest(r))) => {
                ingest.wire.accept();
                self.waiting.push_back(Waiting {
                    since: Instant::now(),
                    request_id: r.request_id,
                    batch_size: r.batch_size as usize,
                    query,
                });
            }
            Ok((h, _)) => ingest.wire.reject(&wire::WireError::WrongKind {
                expected: wire::Kind::SampleRequest,
                found: h.kind,
            }),
            Err(e) => {
                tracing::warn!(error = %e, "rejected a sample request");
                ingest.wire.reject(&e);
            }
        }
    }

    fn new(sample_key: &str, wake: mpsc::SyncSender<Event>) -> Result<Queries, ReplayError> {
        Ok(Queries {
            waiting: VecDeque::new(),
            served: 0,
            dropped: 0,
            sequence: 0,
            replier: Replier::start(sample_key.to_string(), wake)?,
        })
    }

    /// Serves the waiting queries, oldest first, as the rate limiter and the reply thread
    /// allow; one that waited longer than [`QUERY_PATIENCE`] is dropped unanswered.
    fn serve(&mut self, ingest: &mut Ingest) {
        while let Some(front) = self.waiting.front() {
            if front.since.elapsed() > QUERY_PATIENCE {
                self.waiting.pop_front();
                self.dropped += 1;
                continue;
            }
            if !self.replier.has_room() {
                break;
            }
            let Ok(items) = ingest.sample(front.batch_size) else {
                break;
            };
            let Some(asked) = self.waiting.pop_front() else {
                break;
            };
            let bytes = wire::encode(
                0,
                self.sequence,
                &Message::SampleBatch(SampleBatch {
                    request_id: asked.request_id,
                    items,
                }),
            );
            self.sequence += 1;
            self.replier.send(asked.query, bytes);
            self.served += 1;
        }
    }
}

/// Inserts and samples per second, measured about once a second.
struct Rates {
    since: Instant,
    inserts: u64,
    samples: u64,
    inserts_per_sec: f64,
    samples_per_sec: f64,
}

impl Rates {
    fn start(ingest: &Ingest) -> Rates {
        let s = ingest.table.stats();
        Rates {
            since: Instant::now(),
            inserts: s.inserts,
            samples: s.samples,
            inserts_per_sec: 0.0,
            samples_per_sec: 0.0,
        }
    }

    /// Measures again when a second has passed since the last time; whether it did.
    fn tick(&mut self, ingest: &Ingest) -> bool {
        if self.since.elapsed() < Duration::from_secs(1) {
            return false;
        }
        let s = ingest.table.stats();
        let dt = self.since.elapsed().as_secs_f64();
        *self = Rates {
            since: Instant::now(),
            inserts: s.inserts,
            samples: s.samples,
            inserts_per_sec: (s.inserts - self.inserts) as f64 / dt,
            samples_per_sec: (s.samples - self.samples) as f64 / dt,
        };
        true
    }
}

fn build_status(id: &str, ingest: &Ingest, queries: &Queries, rates: &Rates) -> ReplayStatus {
    ReplayStatus {
        v: JSON_VERSION,
        role: Role::Replay,
        id: id.to_string(),
        table: ingest.table.stats(),
        env_steps: ingest.accepted_transitions(),
        inserts_per_sec: rates.inserts_per_sec,
        samples_per_sec: rates.samples_per_sec,
        batches_served: queries.served,
        pending_batches: ingest.pending_batches(),
        waiting_queries: queries.waiting.len(),
        dropped_queries: queries.dropped,
        insert_blocked: ingest.insert_blocked(),
        actors: ingest.actors.clone(),
        rejected: ingest.wire.clone(),
        memory_bytes: resident_bytes(),
        snapshots: ingest.snapshots.clone(),
        t_ms: unix_ms(),
    }
}
