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
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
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
}

fn zerr(e: impl std::fmt::Display) -> ReplayError {
    ReplayError::Zenoh(e.to_string())
}

/// How long a sample query may wait for the rate limiter before it is dropped unanswered (the
/// learner asks again).
const QUERY_PATIENCE: Duration = Duration::from_secs(5);
const FLOW_PERIOD: Duration = Duration::from_millis(100);
/// Most messages waiting for the serving loop (batches, priority updates, sample queries);
/// at the default batch of 64 transitions, about 140 MB.
pub const EVENT_QUEUE: usize = 4096;
/// A loop iteration this long is logged as a stall (queries wait meanwhile).
const SLOW: Duration = Duration::from_secs(2);

enum Event {
    Transitions(Vec<u8>),
    Priorities(Vec<u8>),
    Sample(zenoh::query::Query),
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
    let session = net::open(&cfg.net)?;
    // Bounded: while the serving loop is behind, what does not fit is dropped and counted
    // (`queue_full`); a dropped batch shows as missing at its actor, a dropped query is asked
    // again by the learner.
    let (tx, rx) = mpsc::sync_channel::<Event>(EVENT_QUEUE);
    let overflow = Arc::new(AtomicU64::new(0));
    let enqueue = move |tx: &mpsc::SyncSender<Event>, overflow: &AtomicU64, event| {
        if tx.try_send(event).is_err() {
            overflow.fetch_add(1, Ordering::Relaxed);
        }
    };
    let (t1, o1) = (tx.clone(), overflow.clone());
    let _transitions = session
        .declare_subscriber(keys.transitions_all())
        .callback(move |s| {
            enqueue(
                &t1,
                &o1,
                Event::Transitions(s.payload().to_bytes().into_owned()),
            );
        })
        .wait()
        .map_err(zerr)?;
    let (t2, o2) = (tx.clone(), overflow.clone());
    let _priorities = session
        .declare_subscriber(keys.priorities())
        .callback(move |s| {
            enqueue(
                &t2,
                &o2,
                Event::Priorities(s.payload().to_bytes().into_owned()),
            );
        })
        .wait()
        .map_err(zerr)?;
    let (t3, o3) = (tx, overflow.clone());
    let _sampler = session
        .declare_queryable(keys.replay_sample())
        .callback(move |q| {
            enqueue(&t3, &o3, Event::Sample(q));
        })
        .wait()
        .map_err(zerr)?;
    let flow_pub = session
        .declare_publisher(keys.replay_flow())
        .wait()
        .map_err(zerr)?;
    let mut presence = Presence::declare(&session, &keys, Role::Replay, id)?;
    let sample_key = keys.replay_sample();
    let limits = Limits {
        num_actions,
        ..Limits::default()
    };

    let mut waiting: VecDeque<(Instant, u64, usize, zenoh::query::Query)> = VecDeque::new();
    let (mut served, mut dropped) = (0u64, 0u64);
    let mut sequence = 0u64;
    let mut last_flow = Instant::now() - FLOW_PERIOD;
    let snapshot_every =
        Duration::try_from_secs_f64(cfg.replay.snapshot_every_s).unwrap_or(Duration::MAX);
    let mut rate = (
        Instant::now(),
        ingest.table.stats().inserts,
        ingest.table.stats().samples,
        0.0,
        0.0,
    );

    let mut iteration = Instant::now();
    while !shutdown.load(Ordering::SeqCst) {
        let stalled = iteration.elapsed();
        iteration = Instant::now();
        if stalled >= SLOW {
            tracing::warn!(
                seconds = stalled.as_secs_f64(),
                waiting = waiting.len(),
                "the serving loop stalled"
            );
        }
        // Take every message that is there (waiting at most a few ms for the first).
        let mut first = true;
        loop {
            let event = if first {
                first = false;
                match rx.recv_timeout(Duration::from_millis(5)) {
                    Ok(e) => e,
                    Err(_) => break,
                }
            } else {
                match rx.try_recv() {
                    Ok(e) => e,
                    Err(_) => break,
                }
            };
            match event {
                Event::Transitions(bytes) => {
                    if let Accepted::Rejected = ingest.on_transitions(&bytes)? {
                        tracing::debug!("transition message rejected");
                    }
                }
                Event::Priorities(bytes) => {
                    ingest.on_priorities(&bytes);
                }
                Event::Sample(query) => {
                    let request = query
                        .payload()
                        .map(|p| p.to_bytes().into_owned())
                        .unwrap_or_default();
                    match wire::decode(&request, &limits) {
                        Ok((_, Message::SampleRequest(r))) => {
                            ingest.wire.accept();
                            waiting.push_back((
                                Instant::now(),
                                r.request_id,
                                r.batch_size as usize,
                                query,
                            ));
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
            }
        }
        ingest.drain_pending()?;
        let overflowed = overflow.swap(0, Ordering::Relaxed);
        if overflowed > 0 {
            tracing::warn!(
                dropped = overflowed,
                "the serving loop fell behind: messages dropped"
            );
            ingest.wire.reject_many("queue_full", overflowed);
        }

        // Serve waiting queries, oldest first, as the rate limiter allows.
        while let Some((since, request_id, n, _)) = waiting.front() {
            if since.elapsed() > QUERY_PATIENCE {
                waiting.pop_front();
                dropped += 1;
                continue;
            }
            let (request_id, n) = (*request_id, *n);
            match ingest.sample(n) {
                Ok(items) => {
                    let Some((_, _, _, query)) = waiting.pop_front() else {
                        break;
                    };
                    let bytes = wire::encode(
                        0,
                        sequence,
                        &Message::SampleBatch(SampleBatch { request_id, items }),
                    );
                    sequence += 1;
                    if let Err(e) = query.reply(&sample_key, bytes).wait() {
                        tracing::debug!(error = %e, "sample reply failed");
                    }
                    served += 1;
                }
                Err(_) => break,
            }
        }
        // Sampling may have released held-back inserts.
        ingest.drain_pending()?;

        if last_flow.elapsed() >= FLOW_PERIOD {
            last_flow = Instant::now();
            let flow = Flow {
                v: JSON_VERSION,
                env_steps: ingest.accepted_transitions(),
                insert_blocked: ingest.insert_blocked(),
                size: ingest.table.len(),
                t_ms: unix_ms(),
            };
            if let Ok(body) = serde_json::to_vec(&flow) {
                let _ = flow_pub
                    .put(body)
                    .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                    .wait();
            }
        }
        // Written on a thread of its own: this pauses only to copy the table.
        ingest.snapshot_tick(snapshot_every);
        if rate.0.elapsed() >= Duration::from_secs(1) {
            let s = ingest.table.stats();
            let dt = rate.0.elapsed().as_secs_f64();
            rate = (
                Instant::now(),
                s.inserts,
                s.samples,
                (s.inserts - rate.1) as f64 / dt,
                (s.samples - rate.2) as f64 / dt,
            );
            let status = build_status(id, &ingest, served, waiting.len(), dropped, rate.3, rate.4);
            presence.publish(&status, Duration::ZERO, true);
        }
    }
    ingest.snapshot()?;
    let status = build_status(id, &ingest, served, waiting.len(), dropped, rate.3, rate.4);
    presence.publish(&status, Duration::ZERO, true);
    Ok(status)
}

fn build_status(
    id: &str,
    ingest: &Ingest,
    served: u64,
    waiting: usize,
    dropped: u64,
    inserts_per_sec: f64,
    samples_per_sec: f64,
) -> ReplayStatus {
    ReplayStatus {
        v: JSON_VERSION,
        role: Role::Replay,
        id: id.to_string(),
        table: ingest.table.stats(),
        env_steps: ingest.accepted_transitions(),
        inserts_per_sec,
        samples_per_sec,
        batches_served: served,
        pending_batches: ingest.pending_batches(),
        waiting_queries: waiting,
        dropped_queries: dropped,
        insert_blocked: ingest.insert_blocked(),
        actors: ingest.actors.clone(),
        rejected: ingest.wire.clone(),
        memory_bytes: resident_bytes(),
        snapshots: ingest.snapshots.clone(),
        t_ms: unix_ms(),
    }
}
