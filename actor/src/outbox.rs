//! The outbox: transitions gathered into numbered messages and held until they are delivered.
//!
//! At most once, a message leaves the outbox when it is sent. At least once (the default), it
//! stays until the replay service acknowledges it as durable: at most `window` messages are
//! sent ahead of the last one acknowledged as received, the rest wait (so a burst is slowed at
//! the sender, not dropped at the receiver), and the outbox goes back to the first message not
//! received when acknowledgements stop coming for `resend_after`, or to the first one not
//! durable when the replay service restarts (a new incarnation). The replay service takes an
//! acknowledged sender's messages only in order and drops a second copy, so nothing is inserted
//! twice. Pure: the clock is passed in; zenoh is the caller's.

use latentdrive_common::transition::Transition;
use latentdrive_common::{sequence, wire};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// Buffers an [`Outbox`] keeps for its next messages.
const SPARE_BUFFERS: usize = 8;

/// At least once: the window and the timeout ([`Outbox::acknowledged`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AckPolicy {
    /// Most messages sent and not yet acknowledged as received.
    pub window: usize,
    /// Without an acknowledgement for this long, send again from the first not received.
    pub resend_after: Duration,
}

/// Transitions gathered into messages of `batch` and held until they are delivered: at most
/// `capacity` messages, the oldest dropped (and counted) beyond that. Each message gets the
/// next sequence number of this incarnation (`latentdrive_common::sequence`).
pub struct Outbox {
    actor: u32,
    batch: usize,
    capacity: usize,
    next_sequence: u64,
    gathering: Vec<Transition>,
    /// Messages not yet delivered, oldest first, by sequence number: at most once, those not
    /// sent; at least once, also those sent and not acknowledged as durable.
    kept: VecDeque<(u64, Vec<u8>)>,
    /// Buffers of delivered (or dropped) messages, reused for the next ones.
    spare: Vec<Vec<u8>>,
    acks: Option<Acks>,
    /// Transitions put into messages.
    pub transitions: u64,
    /// Messages dropped from a full outbox.
    pub dropped: u64,
    /// Times the outbox went back to send again (a timeout, a restarted replay service).
    pub resends: u64,
}

/// At least once: where the replay service stands.
struct Acks {
    policy: AckPolicy,
    /// The replay service's incarnation last heard of.
    replay: Option<u64>,
    /// The next message to send.
    next_send: u64,
    /// The first message the replay service has not acknowledged as received.
    received_next: u64,
    /// When an acknowledgement last moved `received_next` (or sending began from idle).
    progress: Instant,
    /// The message that must say the ones before it are gone ([`wire::FLAG_RESYNC`]).
    resync: Option<u64>,
}

impl Outbox {
    /// The at-most-once outbox of actor `actor`, started at `unix_ms` (its incarnation).
    pub fn new(actor: u32, batch: usize, capacity: usize, unix_ms: u64) -> Outbox {
        let first = sequence::first(unix_ms);
        Outbox {
            actor,
            batch: batch.max(1),
            capacity: capacity.max(1),
            next_sequence: first,
            gathering: Vec::with_capacity(batch),
            kept: VecDeque::with_capacity(capacity.clamp(1, 1024) + 1),
            spare: Vec::new(),
            acks: None,
            transitions: 0,
            dropped: 0,
            resends: 0,
        }
    }

    /// The at-least-once outbox: as [`Outbox::new`], its messages kept until acknowledged.
    pub fn acknowledged(
        actor: u32,
        batch: usize,
        capacity: usize,
        unix_ms: u64,
        policy: AckPolicy,
        now: Instant,
    ) -> Outbox {
        let mut outbox = Outbox::new(actor, batch, capacity, unix_ms);
        outbox.acks = Some(Acks {
            policy: AckPolicy {
                window: policy.window.max(1),
                ..policy
            },
            replay: None,
            next_send: outbox.next_sequence,
            received_next: outbox.next_sequence,
            progress: now,
            resync: None,
        });
        outbox
    }

    /// Adds transitions; every full batch becomes a message.
    pub fn extend(&mut self, transitions: impl IntoIterator<Item = Transition>) {
        for t in transitions {
            self.gathering.push(t);
            if self.gathering.len() == self.batch {
                self.seal();
            }
        }
    }

    /// Makes a message of what is gathered, however few (before leaving).
    pub fn flush(&mut self) {
        if !self.gathering.is_empty() {
            self.seal();
        }
    }

    fn seal(&mut self) {
        let mut bytes = self.spare.pop().unwrap_or_default();
        let seq = self.next_sequence;
        wire::encode_transitions_into(&mut bytes, self.actor, seq, &self.gathering);
        if self.acks.is_some() {
            wire::set_transition_flags(&mut bytes, wire::FLAG_ACKED);
        }
        self.transitions += self.gathering.len() as u64;
        self.next_sequence += 1;
        self.gathering.clear();
        self.kept.push_back((seq, bytes));
        if self.kept.len() > self.capacity
            && let Some((old, buffer)) = self.kept.pop_front()
        {
            self.dropped += 1;
            self.recycle(buffer);
            if let (Some(a), Some(&(front, _))) = (&mut self.acks, self.kept.front()) {
                // The replay service may never have had `old`: the next message says so.
                a.resync = Some(front);
                a.next_send = a.next_send.max(old + 1);
                a.received_next = a.received_next.max(old + 1);
            }
        }
    }

    /// Keeps a few buffers for the next messages.
    fn recycle(&mut self, buffer: Vec<u8>) {
        if self.spare.len() < SPARE_BUFFERS {
            self.spare.push(buffer);
        }
    }

    /// Messages held: not sent, or (at least once) not acknowledged as durable.
    pub fn len(&self) -> usize {
        self.kept.len()
    }

    pub fn is_empty(&self) -> bool {
        self.kept.is_empty()
    }

    /// Whether the next message would push the oldest out: at least once, the caller should
    /// wait for the replay service rather than make more.
    pub fn is_full(&self) -> bool {
        self.kept.len() >= self.capacity
    }

    /// The sequence number of the newest message made, if one was.
    pub fn newest(&self) -> Option<u64> {
        let first = sequence::compose(sequence::incarnation(self.next_sequence), 0);
        (self.next_sequence > first).then(|| self.next_sequence - 1)
    }

    /// Messages sent and not yet acknowledged as received (0 at most once).
    pub fn in_flight(&self) -> u64 {
        self.acks
            .as_ref()
            .map_or(0, |a| a.next_send.saturating_sub(a.received_next))
    }

    /// Sends messages oldest first through `send` until it fails (that one stays for the next
    /// try), none is left, or (at least once) the window is full; returns how many went.
    pub fn send<E>(
        &mut self,
        now: Instant,
        mut send: impl FnMut(&[u8]) -> Result<(), E>,
    ) -> Result<u64, E> {
        let Some(a) = &mut self.acks else {
            let mut sent = 0;
            while let Some((_, bytes)) = self.kept.front() {
                send(bytes)?;
                if let Some((_, done)) = self.kept.pop_front() {
                    self.recycle(done);
                }
                sent += 1;
            }
            return Ok(sent);
        };
        let mut sent = 0;
        let Some(&(front, _)) = self.kept.front() else {
            return Ok(0);
        };
        a.next_send = a.next_send.max(front);
        while a.next_send < a.received_next + a.policy.window as u64 {
            let index = (a.next_send - front) as usize;
            let Some((seq, bytes)) = self.kept.get_mut(index) else {
                break;
            };
            if a.resync == Some(*seq) {
                wire::set_transition_flags(bytes, wire::FLAG_RESYNC);
            }
            if a.next_send == a.received_next {
                // Nothing was in flight: the timeout counts from now.
                a.progress = now;
            }
            send(bytes)?;
            a.next_send += 1;
            sent += 1;
        }
        Ok(sent)
    }

    /// The replay service's acknowledgement of this actor's messages (`received` and `durable`
    /// as sequence numbers), or with `None` only its incarnation (it knows nothing of us).
    pub fn on_ack(&mut self, replay: u64, ack: Option<(u64, u64)>, now: Instant) {
        let Some(a) = &mut self.acks else {
            return;
        };
        if a.replay != Some(replay) {
            if a.replay.is_some() {
                // A restarted replay service: what was not durable is gone, send it again.
                self.resends += 1;
                let front = self.kept.front().map_or(self.next_sequence, |k| k.0);
                a.next_send = front;
                a.received_next = front;
                a.progress = now;
            }
            a.replay = Some(replay);
        }
        let mine = sequence::incarnation(self.next_sequence);
        let Some((received, durable)) =
            ack.filter(|&(r, _)| sequence::incarnation(r) == mine && r < self.next_sequence)
        else {
            // An acknowledgement of a previous life of this actor id says nothing of this one.
            return;
        };
        if received + 1 > a.received_next {
            a.received_next = received + 1;
            a.progress = now;
        }
        // What the replay service has needs no resending.
        a.next_send = a.next_send.max(a.received_next);
        while let Some(&(seq, _)) = self.kept.front() {
            if seq > durable || sequence::incarnation(durable) != mine {
                break;
            }
            if let Some((_, done)) = self.kept.pop_front() {
                self.recycle(done);
            }
        }
    }

    /// Goes back to the first message not received when messages are in flight and no
    /// acknowledgement came for the policy's `resend_after`; whether it did.
    pub fn tick(&mut self, now: Instant) -> bool {
        let Some(a) = &mut self.acks else {
            return false;
        };
        if a.next_send > a.received_next && now.duration_since(a.progress) >= a.policy.resend_after
        {
            a.next_send = a.received_next;
            a.progress = now;
            self.resends += 1;
            return true;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::wire::{Limits, Message};

    fn t(step: u32) -> Transition {
        let mut t = Transition::zeroed();
        t.actor = 3;
        t.step = step;
        t
    }

    /// Every message `send` gets: (sequence, flags, first step).
    fn collect(out: &mut Outbox, now: Instant) -> Vec<(u64, u8, u32)> {
        let mut got = Vec::new();
        out.send(now, |bytes: &[u8]| {
            let (h, m) = wire::decode(bytes, &Limits::default()).unwrap();
            let Message::Transitions(b) = m else {
                panic!("not transitions")
            };
            got.push((h.sequence, h.flags, b.transitions[0].step));
            Ok::<(), ()>(())
        })
        .unwrap();
        got
    }

    #[test]
    fn the_outbox_batches_numbers_and_bounds_what_it_holds() {
        let now = Instant::now();
        let mut out = Outbox::new(3, 2, 2, 5_000);
        out.extend((0..5).map(t));
        assert_eq!((out.len(), out.transitions), (2, 4));
        // A third full message pushes the first out.
        out.extend((5..7).map(t));
        assert_eq!((out.len(), out.dropped), (2, 1));
        out.flush();
        assert_eq!((out.len(), out.dropped, out.transitions), (2, 2, 7));
        let mut got = Vec::new();
        let limits = Limits::default();
        let fail_second = |bytes: &[u8]| -> Result<(), ()> {
            if got.len() == 1 {
                return Err(());
            }
            got.push(wire::decode(bytes, &limits).unwrap());
            Ok(())
        };
        assert_eq!(out.send(now, fail_second), Err(()));
        assert_eq!(out.len(), 1, "the failed message stays");
        let (header, Message::Transitions(batch)) = &got[0] else {
            panic!("not transitions");
        };
        // Messages 0 and 1 were dropped: this is number 2 of incarnation 5 (s), unflagged.
        assert_eq!(header.sequence, sequence::compose(5, 2));
        assert_eq!(header.flags, 0);
        assert_eq!(batch.transitions[0].step, 4);
        assert_eq!(out.send(now, |_| Ok::<(), ()>(())), Ok(1));
        assert!(out.is_empty());
    }

    const POLICY: AckPolicy = AckPolicy {
        window: 2,
        resend_after: Duration::from_millis(100),
    };

    #[test]
    fn at_least_once_a_window_is_sent_and_kept_until_durable() {
        let t0 = Instant::now();
        let s = |c| sequence::compose(5, c);
        let mut out = Outbox::acknowledged(3, 1, 8, 5_000, POLICY, t0);
        out.extend((0..4).map(t));
        let acked = wire::FLAG_ACKED;
        assert_eq!(
            collect(&mut out, t0),
            vec![(s(0), acked, 0), (s(1), acked, 1)],
            "a window of two"
        );
        assert_eq!(collect(&mut out, t0), vec![], "the window is full");
        assert_eq!((out.len(), out.in_flight()), (4, 2));
        // Message 0 received and durable, 1 received only: two more may go, 1 is kept.
        out.on_ack(77, Some((s(1), s(0))), t0);
        assert_eq!(out.len(), 3);
        assert_eq!(
            collect(&mut out, t0),
            vec![(s(2), acked, 2), (s(3), acked, 3)]
        );
        out.on_ack(77, Some((s(3), s(3))), t0);
        assert!(out.is_empty());
        assert_eq!(out.resends, 0);
    }

    #[test]
    fn at_least_once_a_silence_sends_again_from_the_first_not_received() {
        let t0 = Instant::now();
        let s = |c| sequence::compose(5, c);
        let mut out = Outbox::acknowledged(3, 1, 8, 5_000, POLICY, t0);
        out.extend((0..3).map(t));
        assert_eq!(collect(&mut out, t0).len(), 2);
        out.on_ack(77, Some((s(0), s(0))), t0);
        assert_eq!(collect(&mut out, t0).len(), 1, "message 2");
        // Message 1 was lost: no acknowledgement moves; after the timeout it goes again.
        assert!(!out.tick(t0 + Duration::from_millis(99)));
        assert!(out.tick(t0 + Duration::from_millis(100)));
        assert_eq!(
            collect(&mut out, t0)
                .iter()
                .map(|m| m.0)
                .collect::<Vec<_>>(),
            vec![s(1), s(2)]
        );
        assert_eq!(out.resends, 1);
        // An acknowledgement of a previous life of this actor id changes nothing.
        out.on_ack(
            77,
            Some((sequence::compose(4, 9), sequence::compose(4, 9))),
            t0,
        );
        assert_eq!(out.len(), 2);
    }

    #[test]
    fn at_least_once_a_restarted_replay_service_gets_what_was_not_durable() {
        let t0 = Instant::now();
        let s = |c| sequence::compose(5, c);
        let mut out = Outbox::acknowledged(3, 1, 8, 5_000, POLICY, t0);
        out.extend((0..2).map(t));
        collect(&mut out, t0);
        out.on_ack(77, Some((s(1), s(0))), t0);
        assert_eq!(collect(&mut out, t0), vec![]);
        // A new incarnation, which knows only what was durable: message 1 goes again.
        out.on_ack(78, None, t0);
        assert_eq!(collect(&mut out, t0), vec![(s(1), wire::FLAG_ACKED, 1)]);
        assert_eq!(out.resends, 1);
    }

    #[test]
    fn at_least_once_an_overflow_tells_the_replay_service_what_is_gone() {
        let t0 = Instant::now();
        let s = |c| sequence::compose(5, c);
        let mut out = Outbox::acknowledged(3, 1, 2, 5_000, POLICY, t0);
        out.extend((0..2).map(t));
        assert!(out.is_full());
        // The third pushes the first out before it was ever sent.
        out.extend([t(2)]);
        assert_eq!((out.len(), out.dropped), (2, 1));
        let got = collect(&mut out, t0);
        assert_eq!(
            got,
            vec![
                (s(1), wire::FLAG_ACKED | wire::FLAG_RESYNC, 1),
                (s(2), wire::FLAG_ACKED, 2)
            ]
        );
    }
}
