//! What the replay service does with messages, without the network: decode and check
//! transition batches, track each actor's sequence numbers (gaps, duplicates, restarts), log
//! accepted batches before inserting them, hold back batches while the rate limiter says the
//! actors are ahead, serve samples, apply priority updates.
//!
//! Sequence numbers carry an incarnation in their high 24 bits (the actor's start time), so a
//! restarted actor is recognised and not mistaken for a duplicate.

use crate::persist::{Durable, Meta, PersistError, SnapshotJob, SnapshotWriter, WrittenSnapshot};
use crate::table::{SampleError, Table};
use latentdrive_common::config::ReplayConfig;
use latentdrive_common::sequence;
use latentdrive_common::status::{ActorRecord, SnapshotStats};
use latentdrive_common::transition::{SampledTransition, Transition};
use latentdrive_common::wire::{self, Ack, Limits, Message, WireStats};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::Path;
use std::time::{Duration, Instant};

/// The table and everything around it. The checkpointer ([`Durable`], or none for a table in
/// memory) is handed in: this module decides what is accepted, `persist` how it is written.
pub struct Ingest {
    pub table: Table,
    durable: Option<Durable>,
    meta: Meta,
    pub actors: BTreeMap<u32, ActorRecord>,
    pending: VecDeque<(u32, u64, Vec<Transition>)>,
    /// Transitions in `pending`.
    held: usize,
    pub wire: WireStats,
    /// Snapshots written since the service started.
    pub snapshots: SnapshotStats,
    limits: Limits,
    snapshot: SnapshotState,
    acks: AckState,
}

/// What the acknowledgements have told the actors, and who is owed a new one.
#[derive(Default)]
struct AckState {
    /// Actors whose received or durable figure moved since the last [`Ingest::take_acks`].
    changed: BTreeSet<u32>,
    /// The durable figure, per actor: the last batch inserted while every accepted batch was in
    /// the log.
    durable: BTreeMap<u32, u64>,
    /// An append failed: the figures wait until a snapshot has what the log missed, and then
    /// catch up with what was accepted.
    lagging: bool,
}

/// Where the background snapshots stand.
#[derive(Default)]
struct SnapshotState {
    /// Started on first use.
    writer: Option<SnapshotWriter>,
    /// When the job being written was begun.
    in_flight: Option<Instant>,
    /// A job that failed, to be written again.
    failed: Option<SnapshotJob>,
    /// When the last one was begun or retried.
    last_attempt: Option<Instant>,
    /// The last written job's copy of the table, for the next copy.
    spare: Vec<crate::table::Item>,
}

/// How soon a failed snapshot, or one that would bring back durability, is tried again.
const SNAPSHOT_RETRY: Duration = Duration::from_secs(1);

/// Most transitions held back while the rate limiter blocks inserts (about 36 MB). Actors that
/// heed the flow signal hold far fewer (each sends for at most one flow period after a block);
/// a batch past the bound is refused (`held_full`), and shows as missing at its actor.
pub const MAX_HELD_TRANSITIONS: usize = 1 << 16;

/// Most actors the table keeps a record of; transitions from more are refused
/// (`too_many_actors`), so that a sender inventing ids cannot grow the records without end.
pub const MAX_ACTORS: usize = 4096;

/// What happened to a transition batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Accepted {
    Inserted(usize),
    /// Held until the rate limiter lets inserts through.
    Held(usize),
    Duplicate,
    /// From an acknowledged sender, after a gap: refused until the batches before it come.
    OutOfOrder,
    Rejected,
}

impl Ingest {
    /// A table kept in `dir` (recovered from it if it holds one), or in memory only.
    pub fn open(
        cfg: &ReplayConfig,
        num_actions: u8,
        dir: Option<&Path>,
    ) -> Result<Ingest, PersistError> {
        Ok(match dir {
            Some(d) => {
                let (durable, table, meta) = Durable::open(d, cfg.clone())?;
                Ingest::new(table, meta, Some(durable), num_actions)
            }
            None => Ingest::new(Table::new(cfg.clone())?, Meta::default(), None, num_actions),
        })
    }

    /// Ingest around a table and what was accepted into it, logging to `durable` if given.
    pub fn new(table: Table, meta: Meta, durable: Option<Durable>, num_actions: u8) -> Ingest {
        let actors = meta
            .last_sequence
            .iter()
            .map(|(&actor, &seq)| {
                (
                    actor,
                    ActorRecord {
                        last_sequence: seq,
                        incarnation: sequence::incarnation(seq),
                        ..ActorRecord::default()
                    },
                )
            })
            .collect();
        // What was recovered is on disk.
        let acks = AckState {
            durable: meta.last_sequence.clone(),
            ..AckState::default()
        };
        Ingest {
            table,
            durable,
            meta,
            actors,
            pending: VecDeque::new(),
            held: 0,
            wire: WireStats::default(),
            snapshots: SnapshotStats::default(),
            limits: Limits {
                num_actions,
                ..Limits::default()
            },
            snapshot: SnapshotState::default(),
            acks,
        }
    }

    /// Transitions accepted since the run began (survives restarts).
    pub fn accepted_transitions(&self) -> u64 {
        self.meta.accepted_transitions
    }

    pub fn pending_batches(&self) -> usize {
        self.pending.len()
    }

    /// Whether actors should wait: batches are being held back.
    pub fn insert_blocked(&self) -> bool {
        !self.pending.is_empty() || !self.table.can_insert(1)
    }

    /// Handles one transition message.
    pub fn on_transitions(&mut self, bytes: &[u8]) -> Result<Accepted, PersistError> {
        let (header, batch) = match wire::decode(bytes, &self.limits) {
            Ok((h, Message::Transitions(b))) => (h, b),
            Ok((h, _)) => {
                self.wire.reject(&wire::WireError::WrongKind {
                    expected: wire::Kind::Transitions,
                    found: h.kind,
                });
                return Ok(Accepted::Rejected);
            }
            Err(e) => {
                tracing::warn!(error = %e, "rejected a transition message");
                self.wire.reject(&e);
                return Ok(Accepted::Rejected);
            }
        };
        let actor = header.sender;
        if batch.transitions.iter().any(|t| t.actor != actor) {
            // Well-formed but claiming another actor's transitions.
            self.wire.reject_as("actor_mismatch");
            return Ok(Accepted::Rejected);
        }
        let n = batch.transitions.len();
        let insert_now = self.pending.is_empty() && self.table.can_insert(n);
        if !insert_now && self.held + n > MAX_HELD_TRANSITIONS {
            // Not recorded as received: the actor's next batch shows this one as missing.
            self.wire.reject_as("held_full");
            return Ok(Accepted::Rejected);
        }
        if self.actors.len() >= MAX_ACTORS && !self.actors.contains_key(&actor) {
            self.wire.reject_as("too_many_actors");
            return Ok(Accepted::Rejected);
        }
        self.wire.accept();
        let seq = header.sequence;
        let rec = self.actors.entry(actor).or_default();
        // Whatever comes, the sender hears where it stands (a resend or a gap says it is lost).
        self.acks.changed.insert(actor);
        let acked = header.flags & wire::FLAG_ACKED != 0;
        let resync = header.flags & wire::FLAG_RESYNC != 0;
        rec.acked = acked;
        let (incarnation, counter) = (sequence::incarnation(seq), sequence::counter(seq));
        let last_counter = sequence::counter(rec.last_sequence);
        if rec.batches > 0 || rec.last_sequence > 0 {
            if incarnation != rec.incarnation {
                rec.restarts += 1;
            } else if counter <= last_counter {
                rec.duplicates += 1;
                return Ok(Accepted::Duplicate);
            } else if counter > last_counter + 1 && acked && !resync {
                // Go-back-N: the sender still holds the ones between and resends them.
                rec.out_of_order += 1;
                return Ok(Accepted::OutOfOrder);
            } else if counter > last_counter + 1 {
                rec.note_missing(last_counter + 1, counter - 1);
            }
        }
        rec.incarnation = incarnation;
        rec.last_sequence = seq;
        rec.batches += 1;
        rec.transitions += batch.transitions.len() as u64;
        rec.max_policy_version = batch
            .transitions
            .iter()
            .map(|t| t.policy_version)
            .fold(rec.max_policy_version, u64::max);
        if insert_now {
            self.insert(actor, seq, batch.transitions)?;
            Ok(Accepted::Inserted(n))
        } else {
            self.held += n;
            self.pending.push_back((actor, seq, batch.transitions));
            Ok(Accepted::Held(n))
        }
    }

    fn insert(
        &mut self,
        actor: u32,
        seq: u64,
        transitions: Vec<Transition>,
    ) -> Result<(), PersistError> {
        // Logged before it is applied: an accepted batch survives a crash. If the log fails (a
        // full disk) the batch is still accepted and served; the status counts it as unlogged
        // until a snapshot holds it.
        if let Some(d) = &mut self.durable {
            match d.record_batch(actor, seq, &transitions) {
                Ok(()) => {}
                Err(PersistError::Suspended(_)) => {}
                Err(e) => {
                    tracing::error!(error = %e, "appending to the replay log failed: accepted batches are not durable until a snapshot is written");
                    self.snapshots.last_error = Some(e.to_string());
                }
            }
            self.snapshots.unlogged_batches = d.unlogged_batches();
        }
        self.table.insert_batch(&transitions);
        self.meta.record(actor, seq, transitions.len());
        self.acks.changed.insert(actor);
        if self.logged() && !self.acks.lagging {
            self.acks.durable.insert(actor, seq);
        } else {
            self.acks.lagging = true;
        }
        Ok(())
    }

    /// Whether every accepted batch is on disk (in the log or a snapshot), or there is no disk.
    fn logged(&self) -> bool {
        self.durable
            .as_ref()
            .is_none_or(|d| d.unlogged_batches() == 0)
    }

    /// The acknowledgements owed: of the actors whose figures moved since the last call, or of
    /// every actor with `all`. An actor's `durable` is the last batch in the log (in the table,
    /// without one), held where it was while accepted batches are not logged.
    pub fn take_acks(&mut self, all: bool) -> Vec<Ack> {
        if self.acks.lagging && self.logged() {
            // A snapshot holds what the log missed: everything accepted is durable again.
            self.acks.lagging = false;
            for (&actor, &seq) in &self.meta.last_sequence {
                if self.acks.durable.insert(actor, seq) != Some(seq) {
                    self.acks.changed.insert(actor);
                }
            }
        }
        let changed = std::mem::take(&mut self.acks.changed);
        let who: Vec<u32> = if all {
            self.actors.keys().copied().collect()
        } else {
            changed.into_iter().collect()
        };
        who.into_iter()
            .filter_map(|actor| {
                let rec = self.actors.get(&actor)?;
                Some(Ack {
                    actor,
                    received: rec.last_sequence,
                    durable: self.acks.durable.get(&actor).copied().unwrap_or(0),
                })
            })
            .collect()
    }

    /// Inserts held-back batches as far as the rate limiter allows; returns how many.
    pub fn drain_pending(&mut self) -> Result<usize, PersistError> {
        let mut n = 0;
        while let Some((_, _, t)) = self.pending.front() {
            if !self.table.can_insert(t.len()) {
                break;
            }
            if let Some((actor, seq, t)) = self.pending.pop_front() {
                self.held -= t.len();
                self.insert(actor, seq, t)?;
                n += 1;
            }
        }
        Ok(n)
    }

    pub fn sample(&mut self, n: usize) -> Result<Vec<SampledTransition>, SampleError> {
        self.table.sample(n)
    }

    /// Handles a priority-update message; returns how many priorities were applied.
    pub fn on_priorities(&mut self, bytes: &[u8]) -> usize {
        match wire::decode(bytes, &self.limits) {
            Ok((_, Message::Priorities(p))) => {
                self.wire.accept();
                let updates: Vec<(u64, f64)> =
                    p.updates.iter().map(|&(k, v)| (k, v as f64)).collect();
                self.table.update_priorities(&updates)
            }
            Ok((h, _)) => {
                self.wire.reject(&wire::WireError::WrongKind {
                    expected: wire::Kind::Priorities,
                    found: h.kind,
                });
                0
            }
            Err(e) => {
                tracing::warn!(error = %e, "rejected a priority message");
                self.wire.reject(&e);
                0
            }
        }
    }

    /// Starts a snapshot in the background when one is due: `every` since the last, or sooner
    /// (every [`SNAPSHOT_RETRY`]) when the last one failed or accepted batches are not on disk;
    /// and takes in the one finished since. Serving waits only while the table is copied.
    pub fn snapshot_tick(&mut self, every: Duration) {
        let Some(durable) = &mut self.durable else {
            return;
        };
        if let Some(finished) = self
            .snapshot
            .writer
            .as_ref()
            .and_then(|w| w.finished(Duration::ZERO))
        {
            Self::written(durable, &mut self.snapshot, &mut self.snapshots, finished);
        }
        if self.snapshot.in_flight.is_some() {
            return;
        }
        let troubled = self.snapshot.failed.is_some() || durable.unlogged_batches() > 0;
        let wait = if troubled {
            SNAPSHOT_RETRY.min(every)
        } else {
            every
        };
        let since = *self.snapshot.last_attempt.get_or_insert_with(Instant::now);
        if since.elapsed() < wait {
            return;
        }
        let start = Instant::now();
        self.snapshot.last_attempt = Some(start);
        let job = match self.snapshot.failed.take() {
            Some(job) => job,
            None => match durable.begin_snapshot_into(
                &self.table,
                &self.meta,
                std::mem::take(&mut self.snapshot.spare),
            ) {
                Ok(job) => job,
                Err(e) => {
                    tracing::warn!(error = %e, "could not begin a snapshot; trying again");
                    self.snapshots.failed += 1;
                    self.snapshots.last_error = Some(e.to_string());
                    return;
                }
            },
        };
        let pause_ms = start.elapsed().as_secs_f64() * 1e3;
        self.snapshots.pause_ms_max = self.snapshots.pause_ms_max.max(pause_ms);
        if self.snapshot.writer.is_none() {
            match SnapshotWriter::spawn() {
                Ok(w) => self.snapshot.writer = Some(w),
                Err(e) => {
                    tracing::warn!(error = %e, "no snapshot thread");
                    self.snapshot.failed = Some(job);
                    return;
                }
            }
        }
        if let Some(w) = &self.snapshot.writer {
            self.snapshot.in_flight = Some(start);
            w.submit(job);
        }
    }

    /// Takes in a job the writer finished.
    fn written(
        durable: &mut Durable,
        state: &mut SnapshotState,
        stats: &mut SnapshotStats,
        (job, result, _): WrittenSnapshot,
    ) {
        let ms = state
            .in_flight
            .take()
            .map_or(0.0, |t| t.elapsed().as_secs_f64() * 1e3);
        match result {
            Ok(bytes) => {
                durable.snapshot_written(&job);
                stats.taken += 1;
                stats.last_ms = ms;
                stats.max_ms = stats.max_ms.max(ms);
                stats.last_bytes = bytes;
                stats.unlogged_batches = durable.unlogged_batches();
                if stats.unlogged_batches == 0 && stats.last_error.take().is_some() {
                    tracing::info!("snapshot written: every accepted batch is on disk again");
                }
                state.spare = job.into_spare();
            }
            Err(e) => {
                tracing::warn!(error = %e, "snapshot failed; trying again");
                stats.failed += 1;
                stats.last_error = Some(e.to_string());
                state.failed = Some(job);
            }
        }
    }

    /// Writes a snapshot now and waits for it (when the table is durable): the one in the
    /// background is waited for, a failed one written again, then one of the table as it is.
    pub fn snapshot(&mut self) -> Result<(), PersistError> {
        let Some(durable) = &mut self.durable else {
            return Ok(());
        };
        if self.snapshot.in_flight.is_some() {
            let finished = self
                .snapshot
                .writer
                .as_ref()
                .and_then(|w| w.finished(Duration::from_secs(600)));
            match finished {
                Some(f) => Self::written(durable, &mut self.snapshot, &mut self.snapshots, f),
                None => return Err(PersistError::SnapshotPending),
            }
        }
        if let Some(job) = self.snapshot.failed.take() {
            if let Err(e) = job.write() {
                self.snapshot.failed = Some(job);
                return Err(e);
            }
            durable.snapshot_written(&job);
        }
        let start = Instant::now();
        let job = durable.begin_snapshot(&self.table, &self.meta)?;
        let bytes = match job.write() {
            Ok(bytes) => bytes,
            Err(e) => {
                self.snapshot.failed = Some(job);
                return Err(e);
            }
        };
        durable.snapshot_written(&job);
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let s = &mut self.snapshots;
        s.taken += 1;
        s.last_ms = ms;
        s.max_ms = s.max_ms.max(ms);
        s.last_bytes = bytes;
        s.unlogged_batches = durable.unlogged_batches();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::wire::encode_transitions;

    fn batch(actor: u32, n: usize, tag: u32) -> Vec<Transition> {
        (0..n)
            .map(|i| {
                let mut t = Transition::zeroed();
                t.actor = actor;
                t.step = tag * 1000 + i as u32;
                t
            })
            .collect()
    }

    fn cfg(spi: f64) -> ReplayConfig {
        ReplayConfig {
            capacity: 100,
            min_size: 10,
            samples_per_insert: spi,
            rate_tolerance: 20.0,
            ..ReplayConfig::default()
        }
    }

    #[test]
    fn gaps_duplicates_and_restarts_are_told_apart() {
        let mut ing = Ingest::open(&cfg(0.0), 3, None).unwrap();
        let inc = sequence::compose(5, 0);
        assert_eq!(
            ing.on_transitions(&encode_transitions(1, inc, &batch(1, 4, 0)))
                .unwrap(),
            Accepted::Inserted(4)
        );
        assert_eq!(
            ing.on_transitions(&encode_transitions(1, inc + 1, &batch(1, 4, 1)))
                .unwrap(),
            Accepted::Inserted(4)
        );
        assert_eq!(
            ing.on_transitions(&encode_transitions(1, inc + 1, &batch(1, 4, 1)))
                .unwrap(),
            Accepted::Duplicate
        );
        assert_eq!(
            ing.on_transitions(&encode_transitions(1, inc + 4, &batch(1, 4, 2)))
                .unwrap(),
            Accepted::Inserted(4)
        );
        // The actor restarts: a new incarnation begins at counter 0.
        let inc2 = sequence::compose(6, 0);
        assert_eq!(
            ing.on_transitions(&encode_transitions(1, inc2, &batch(1, 4, 3)))
                .unwrap(),
            Accepted::Inserted(4)
        );
        let r = &ing.actors[&1];
        assert_eq!((r.gaps, r.duplicates, r.restarts, r.batches), (2, 1, 1, 4));
        assert_eq!(r.missing, vec![[2, 3]], "the counters that never came");
        assert_eq!(ing.table.len(), 16);
        assert_eq!(ing.accepted_transitions(), 16);
        // Garbage and a batch claiming another actor's transitions are rejected, not inserted.
        assert_eq!(ing.on_transitions(b"garbage").unwrap(), Accepted::Rejected);
        assert_eq!(
            ing.on_transitions(&encode_transitions(2, 0, &batch(1, 2, 0)))
                .unwrap(),
            Accepted::Rejected
        );
        assert_eq!(ing.table.len(), 16);
        assert_eq!(ing.wire.rejected, 2);
    }

    /// A batch of an acknowledged sender, with `flags` besides [`wire::FLAG_ACKED`].
    fn acked(actor: u32, seq: u64, tag: u32, flags: u8) -> Vec<u8> {
        let mut bytes = encode_transitions(actor, seq, &batch(actor, 4, tag));
        wire::set_transition_flags(&mut bytes, wire::FLAG_ACKED | flags);
        bytes
    }

    #[test]
    fn an_acknowledged_sender_is_taken_in_order_and_told_what_is_held() {
        let mut ing = Ingest::open(&cfg(0.0), 3, None).unwrap();
        let inc = sequence::compose(5, 0);
        let ack = |received, durable| Ack {
            actor: 1,
            received,
            durable,
        };
        assert_eq!(ing.take_acks(false), vec![]);
        assert_eq!(
            ing.on_transitions(&acked(1, inc, 0, 0)).unwrap(),
            Accepted::Inserted(4)
        );
        assert_eq!(ing.take_acks(false), vec![ack(inc, inc)]);
        assert_eq!(ing.take_acks(false), vec![], "nothing moved");
        // A gap: refused, nothing counted missing; the sender is told again where it stands.
        assert_eq!(
            ing.on_transitions(&acked(1, inc + 2, 2, 0)).unwrap(),
            Accepted::OutOfOrder
        );
        assert_eq!(ing.take_acks(false), vec![ack(inc, inc)]);
        // The resend from the gap goes in; a second copy is a duplicate.
        for (seq, tag) in [(inc + 1, 1), (inc + 2, 2)] {
            assert_eq!(
                ing.on_transitions(&acked(1, seq, tag, 0)).unwrap(),
                Accepted::Inserted(4)
            );
        }
        assert_eq!(
            ing.on_transitions(&acked(1, inc + 2, 2, 0)).unwrap(),
            Accepted::Duplicate
        );
        // A sender that let go of batches (its outbox overflowed) says so: the gap is taken.
        assert_eq!(
            ing.on_transitions(&acked(1, inc + 5, 5, wire::FLAG_RESYNC))
                .unwrap(),
            Accepted::Inserted(4)
        );
        assert_eq!(ing.take_acks(false), vec![ack(inc + 5, inc + 5)]);
        let r = &ing.actors[&1];
        assert!(r.acked);
        assert_eq!(
            (r.out_of_order, r.duplicates, r.gaps, r.batches),
            (1, 1, 2, 4)
        );
        assert_eq!(ing.table.len(), 16);
        // An unacknowledged sender's gap is taken and counted, as before.
        let other = sequence::compose(9, 0);
        ing.on_transitions(&encode_transitions(2, other, &batch(2, 4, 0)))
            .unwrap();
        assert_eq!(
            ing.on_transitions(&encode_transitions(2, other + 3, &batch(2, 4, 3)))
                .unwrap(),
            Accepted::Inserted(4)
        );
        assert_eq!(ing.actors[&2].gaps, 2);
        // Every actor, when asked for all.
        assert_eq!(ing.take_acks(true).len(), 2);
    }

    #[test]
    fn held_batches_are_received_but_not_durable() {
        // 1 sample per insert: after min size + tolerance inserts, batches are held.
        let mut ing = Ingest::open(&cfg(1.0), 3, None).unwrap();
        let mut last = (0, 0);
        for seq in 0..10u64 {
            ing.on_transitions(&acked(1, seq, seq as u32, 0)).unwrap();
            if let Some(a) = ing.take_acks(false).pop() {
                last = (a.received, a.durable);
            }
        }
        let held = ing.pending_batches() as u64;
        assert!(held > 0, "some batches held");
        assert_eq!(ing.table.len() as u64, 4 * (10 - held));
        assert_eq!(
            last,
            (9, 9 - held),
            "all received, the held ones not durable"
        );
        while ing.pending_batches() > 0 {
            ing.sample(20).unwrap();
            ing.drain_pending().unwrap();
        }
        assert_eq!(
            ing.take_acks(false),
            vec![Ack {
                actor: 1,
                received: 9,
                durable: 9
            }]
        );
    }

    #[test]
    fn batches_wait_while_the_rate_limiter_holds_inserts_back() {
        // 1 sample per insert, min size 10, tolerance 20 inserts.
        let mut ing = Ingest::open(&cfg(1.0), 3, None).unwrap();
        let mut held = 0;
        for seq in 0..10u64 {
            match ing
                .on_transitions(&encode_transitions(1, seq, &batch(1, 5, seq as u32)))
                .unwrap()
            {
                Accepted::Held(_) => held += 1,
                Accepted::Inserted(_) => {}
                other => panic!("{other:?}"),
            }
        }
        // At most min_size + tolerance inserts before any sample: 30 of the 50.
        assert_eq!(ing.table.len(), 30);
        assert_eq!(held, 4);
        assert!(ing.insert_blocked());
        // Sampling releases them.
        ing.sample(10).unwrap();
        ing.sample(10).unwrap();
        assert_eq!(ing.drain_pending().unwrap(), 4);
        assert_eq!(ing.table.len(), 50);
        assert_eq!(ing.pending_batches(), 0);
    }

    #[test]
    fn held_back_batches_and_actor_records_are_bounded() {
        // An actor that ignores the flow signal while inserts are blocked.
        let mut ing = Ingest::open(&cfg(1.0), 3, None).unwrap();
        let per_batch = 4096;
        let mut seq = 0u64;
        let mut held = 0usize;
        let mut refused = 0u64;
        for _ in 0..(MAX_HELD_TRANSITIONS / per_batch + 8) {
            match ing
                .on_transitions(&encode_transitions(1, seq, &batch(1, per_batch, 0)))
                .unwrap()
            {
                Accepted::Held(n) => held += n,
                Accepted::Rejected => refused += 1,
                Accepted::Inserted(_) => {}
                other => panic!("not {other:?}"),
            }
            seq += 1;
        }
        assert!(held <= MAX_HELD_TRANSITIONS, "{held} held");
        assert!(held > MAX_HELD_TRANSITIONS - per_batch, "{held} held");
        assert!(refused >= 7, "{refused} refused");
        assert_eq!(ing.wire.rejected_by_reason["held_full"], refused);
        // Refused batches are not recorded as received: the actor's next accepted batch shows
        // them as missing.
        assert_eq!(ing.actors[&1].batches + refused, seq);

        // Records for at most MAX_ACTORS actors.
        let mut ing = Ingest::open(&cfg(0.0), 3, None).unwrap();
        for actor in 0..(MAX_ACTORS as u32 + 10) {
            ing.on_transitions(&encode_transitions(actor, 0, &batch(actor, 1, 0)))
                .unwrap();
        }
        assert_eq!(ing.actors.len(), MAX_ACTORS);
        assert_eq!(ing.wire.rejected_by_reason["too_many_actors"], 10);
        // A known actor still gets through.
        assert_eq!(
            ing.on_transitions(&encode_transitions(5, 1, &batch(5, 1, 1)))
                .unwrap(),
            Accepted::Inserted(1)
        );
    }

    #[test]
    fn a_durable_table_comes_back_after_a_crash() {
        let dir = std::env::temp_dir().join(format!("ld-ingest-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        {
            let mut ing = Ingest::open(&cfg(0.0), 3, Some(&dir)).unwrap();
            for s in 0..5u64 {
                ing.on_transitions(&encode_transitions(7, s, &batch(7, 3, s as u32)))
                    .unwrap();
            }
            ing.snapshot().unwrap();
            for s in 5..8u64 {
                ing.on_transitions(&encode_transitions(7, s, &batch(7, 3, s as u32)))
                    .unwrap();
            }
            // Dropped without a snapshot: the log holds the last three.
        }
        let mut ing = Ingest::open(&cfg(0.0), 3, Some(&dir)).unwrap();
        assert_eq!(ing.table.len(), 24);
        assert_eq!(ing.accepted_transitions(), 24);
        assert_eq!(ing.actors[&7].last_sequence, 7);
        // The actor's next message continues without a gap; a resend is a duplicate.
        assert_eq!(
            ing.on_transitions(&encode_transitions(7, 7, &batch(7, 3, 7)))
                .unwrap(),
            Accepted::Duplicate
        );
        assert_eq!(
            ing.on_transitions(&encode_transitions(7, 8, &batch(7, 3, 8)))
                .unwrap(),
            Accepted::Inserted(3)
        );
        assert_eq!(ing.actors[&7].gaps, 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Ticks the snapshots until `done` holds (or 30 s pass).
    fn tick_until(ing: &mut Ingest, every: Duration, done: impl Fn(&Ingest) -> bool) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while !done(ing) {
            assert!(Instant::now() < deadline, "{:?}", ing.snapshots);
            ing.snapshot_tick(every);
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    #[test]
    fn background_snapshots_lose_nothing_accepted_while_they_are_written() {
        let dir = std::env::temp_dir().join(format!("ld-ingest-bg-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let send = |ing: &mut Ingest, s: u64| {
            ing.on_transitions(&encode_transitions(7, s, &batch(7, 3, s as u32)))
                .unwrap()
        };
        {
            let mut ing = Ingest::open(&cfg(0.0), 3, Some(&dir)).unwrap();
            for s in 0..5u64 {
                send(&mut ing, s);
            }
            ing.snapshot_tick(Duration::ZERO);
            for s in 5..8u64 {
                assert_eq!(send(&mut ing, s), Accepted::Inserted(3));
            }
            tick_until(&mut ing, Duration::from_secs(3600), |i| {
                i.snapshots.taken == 1
            });
            assert_eq!(ing.snapshots.unlogged_batches, 0);
            assert_eq!(ing.snapshots.failed, 0);
            send(&mut ing, 8);
            // Dropped without a last snapshot.
        }
        let ing = Ingest::open(&cfg(0.0), 3, Some(&dir)).unwrap();
        assert_eq!(ing.table.len(), 27);
        assert_eq!(ing.actors[&7].last_sequence, 8);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failing_log_is_reported_and_a_snapshot_makes_everything_durable_again() {
        let dir = std::env::temp_dir().join(format!("ld-ingest-full-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        {
            let mut ing = Ingest::open(&cfg(0.0), 3, Some(&dir)).unwrap();
            ing.durable.as_mut().unwrap().break_log();
            for s in 0..4u64 {
                let accepted = ing
                    .on_transitions(&encode_transitions(7, s, &batch(7, 3, s as u32)))
                    .unwrap();
                assert_eq!(accepted, Accepted::Inserted(3), "accepted and served");
            }
            assert_eq!(ing.snapshots.unlogged_batches, 4);
            assert!(ing.snapshots.last_error.is_some());
            assert_eq!(ing.sample(5).unwrap().len(), 5);
            tick_until(&mut ing, Duration::from_secs(3600), |i| {
                i.snapshots.unlogged_batches == 0
            });
            assert_eq!(ing.snapshots.last_error, None);
        }
        let ing = Ingest::open(&cfg(0.0), 3, Some(&dir)).unwrap();
        assert_eq!(ing.table.len(), 12);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
