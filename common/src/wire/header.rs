//! The format's constants (magic, version, the size of every fixed part), the kind byte and the
//! decoded header.

use std::fmt;

use crate::transition::LATENT_DIM;

/// The four bytes every message starts with.
pub const MAGIC: [u8; 4] = *b"LDRV";
/// The wire version this build writes.
///
/// Version 2: byte 519 of a transition record, reserved (0) in version 1, holds the previous
/// action; 0 still means none, so the replay service's files of version-1 records read as
/// transitions without one.
///
/// Version 3: header byte 7, reserved (0) in version 2, holds [`flags`](FLAG_ACKED) on
/// transition messages, and kind 6 ([`Kind::Acks`]) is new. A version-2 message still decodes
/// (as one without flags): an actor of the last release feeds this replay service, at most once.
pub const WIRE_VERSION: u16 = 3;
/// The oldest wire version this build accepts ([`WIRE_VERSION`] − 1: its messages are
/// version-3 messages without flags or acknowledgements).
pub const OLDEST_WIRE_VERSION: u16 = 2;
/// Offset of the flags byte in the header.
pub const FLAGS_OFFSET: usize = 7;
/// Transition flag: the sender keeps this batch until it is acknowledged and resends what is
/// not, so the receiver accepts its batches only in order (the next sequence number), and a
/// batch it already holds is a resend, dropped.
pub const FLAG_ACKED: u8 = 1;
/// Transition flag, with [`FLAG_ACKED`]: the sender no longer holds the batches before this one
/// (its outbox overflowed), so the receiver accepts the gap before it.
pub const FLAG_RESYNC: u8 = 2;
/// Every flag a transition message may carry; other kinds carry none.
pub const TRANSITION_FLAGS: u8 = FLAG_ACKED | FLAG_RESYNC;
/// Size of one acknowledgement (actor u32, received u64, durable u64).
pub const ACK_BYTES: usize = 4 + 8 + 8;
/// Size of the message header.
pub const HEADER_BYTES: usize = 24;
/// Size of one encoded [`Transition`](crate::transition::Transition).
pub const TRANSITION_BYTES: usize = 2 * LATENT_DIM * 4 + 4 + 4 + 4 + 4 + 8 + 8;
/// Size of one encoded [`SampledTransition`](crate::transition::SampledTransition) (key, probability, weight, transition record).
pub const SAMPLED_TRANSITION_BYTES: usize = 8 + 8 + 4 + TRANSITION_BYTES;
/// Size of one encoded priority update (key u64, priority f32).
pub const PRIORITY_BYTES: usize = 8 + 4;
/// Size of a [`SampleRequest`](super::SampleRequest) payload.
pub const SAMPLE_REQUEST_BYTES: usize = 8 + 4;
/// Size of the fixed part of a [`WeightsMsg`](super::WeightsMsg) payload (before the safetensors bytes).
pub const WEIGHTS_FIXED_BYTES: usize = 8 + 8 + 1 + 3 + 4;

/// What a message carries; the header's `kind` byte.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Kind {
    /// Actor → replay: a batch of transitions ([`TransitionBatch`](super::TransitionBatch)).
    Transitions = 1,
    /// Learner → actors: network weights ([`WeightsMsg`](super::WeightsMsg)).
    Weights = 2,
    /// Learner → replay: ask for a batch ([`SampleRequest`](super::SampleRequest)).
    SampleRequest = 3,
    /// Replay → learner: the sampled batch ([`SampleBatch`](super::SampleBatch)).
    SampleBatch = 4,
    /// Learner → replay: new priorities ([`PriorityUpdate`](super::PriorityUpdate)).
    Priorities = 5,
    /// Replay → actors: the batches received and made durable ([`AckBatch`](super::AckBatch)).
    Acks = 6,
}

impl Kind {
    /// Every kind, in wire order.
    pub const ALL: [Kind; 6] = [
        Kind::Transitions,
        Kind::Weights,
        Kind::SampleRequest,
        Kind::SampleBatch,
        Kind::Priorities,
        Kind::Acks,
    ];

    /// The kind for a header byte, if any.
    pub fn from_u8(byte: u8) -> Option<Kind> {
        match byte {
            1 => Some(Kind::Transitions),
            2 => Some(Kind::Weights),
            3 => Some(Kind::SampleRequest),
            4 => Some(Kind::SampleBatch),
            5 => Some(Kind::Priorities),
            6 => Some(Kind::Acks),
            _ => None,
        }
    }

    /// A stable lower-case name (logs, status JSON).
    pub fn name(self) -> &'static str {
        match self {
            Kind::Transitions => "transitions",
            Kind::Weights => "weights",
            Kind::SampleRequest => "sample_request",
            Kind::SampleBatch => "sample_batch",
            Kind::Priorities => "priorities",
            Kind::Acks => "acks",
        }
    }
}

impl fmt::Display for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The decoded header of a message (magic, version and lengths are checked, not kept).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// What the payload is.
    pub kind: Kind,
    /// Who sent it (actor id, or a service's id).
    pub sender: u32,
    /// The sender's message counter, for detecting loss and reordering.
    pub sequence: u64,
    /// [`FLAG_ACKED`], [`FLAG_RESYNC`] (transition messages only; 0 otherwise).
    pub flags: u8,
}
