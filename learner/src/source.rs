//! Where the learner's batches come from (Acme's "dataset" side of a learner): any
//! [`SampleSource`]. [`RemoteReplay`] asks the replay service over zenoh, with several requests
//! in flight to hide the round trip; a table inside the learner's process is another source,
//! wired where both crates meet (the `latentdrive` binary), so this crate needs no replay crate.

use latentdrive_common::keys::Keys;
use latentdrive_common::transition::SampledTransition;
use latentdrive_common::wire::{
    self, Limits, Message, PriorityUpdate, SampleRequest, WireError, WireStats,
};
use std::collections::VecDeque;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// A source that can no longer give batches (its table's files failed, its session closed).
#[derive(Debug, thiserror::Error)]
#[error("sample source: {0}")]
pub struct SourceError(pub String);

/// Where batches come from.
pub trait SampleSource {
    /// The next batch, or `None` if none arrived within a short wait.
    fn next_batch(&mut self) -> Result<Option<Vec<SampledTransition>>, SourceError>;
    /// New priorities for sampled keys (prioritized replay).
    fn update_priorities(&mut self, updates: Vec<(u64, f32)>);
    /// Counters of the messages it decoded (batches from the network), for the status.
    fn wire_stats(&self) -> WireStats {
        WireStats::default()
    }
}

/// How long a sample query may take (the replay service waits for the rate limiter).
const QUERY_TIMEOUT: Duration = Duration::from_secs(10);
/// How long [`RemoteReplay::next_batch`] waits for the oldest request's reply.
const REPLY_WAIT: Duration = Duration::from_millis(50);

type Pending = (
    u64,
    zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
    Instant,
);

/// The replay service, queried over zenoh with `in_flight` requests outstanding.
pub struct RemoteReplay {
    session: zenoh::Session,
    key: String,
    priorities: zenoh::pubsub::Publisher<'static>,
    batch_size: usize,
    in_flight: usize,
    pending: VecDeque<Pending>,
    next_id: u64,
    sequence: u64,
    limits: Limits,
    wire: WireStats,
}

impl RemoteReplay {
    pub fn new(
        session: &zenoh::Session,
        keys: &Keys,
        batch_size: usize,
        in_flight: usize,
        num_actions: u8,
    ) -> Result<Self, SourceError> {
        let priorities = session
            .declare_publisher(keys.priorities())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| SourceError(e.to_string()))?;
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

    fn request(&mut self) -> Result<(), SourceError> {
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
            .map_err(|e| SourceError(e.to_string()))?;
        self.pending.push_back((id, replies, Instant::now()));
        Ok(())
    }

    /// The batch in a reply to request `id`; anything else is counted and dropped.
    fn accept(&mut self, id: u64, payload: &[u8]) -> Option<Vec<SampledTransition>> {
        match wire::decode(payload, &self.limits) {
            Ok((_, Message::SampleBatch(b))) if b.request_id == id => {
                self.wire.accept();
                Some(b.items)
            }
            Ok((_, Message::SampleBatch(_))) => {
                self.wire.reject_as("stale_request");
                None
            }
            Ok((h, _)) => {
                self.wire.reject(&WireError::WrongKind {
                    expected: wire::Kind::SampleBatch,
                    found: h.kind,
                });
                None
            }
            Err(e) => {
                tracing::warn!(error = %e, "rejected a sample batch");
                self.wire.reject(&e);
                None
            }
        }
    }
}

impl SampleSource for RemoteReplay {
    fn next_batch(&mut self) -> Result<Option<Vec<SampledTransition>>, SourceError> {
        while self.pending.len() < self.in_flight {
            self.request()?;
        }
        let Some((id, replies, since)) = self.pending.pop_front() else {
            return Ok(None);
        };
        match replies.recv_timeout(REPLY_WAIT) {
            // An error reply: the next call asks again.
            Ok(Some(reply)) => Ok(reply
                .result()
                .ok()
                .and_then(|sample| self.accept(id, &sample.payload().to_bytes()))),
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

    fn wire_stats(&self) -> WireStats {
        self.wire.clone()
    }
}
