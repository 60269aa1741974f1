//! The versioned binary wire format spoken between actors, the replay service and the learner.
//!
//! Every message is one header followed by one payload; all integers and floats are
//! little-endian, floats are IEEE-754 bit patterns. Encoding is canonical: a message that
//! decodes re-encodes to exactly the same bytes.
//!
//! Header ([`HEADER_BYTES`] = 24 bytes):
//!
//! | offset | size | field       | notes                                         |
//! |-------:|-----:|-------------|-----------------------------------------------|
//! | 0      | 4    | magic       | `b"LDRV"`                                     |
//! | 4      | 2    | version     | u16, [`WIRE_VERSION`]                         |
//! | 6      | 1    | kind        | u8, [`Kind`]                                  |
//! | 7      | 1    | reserved    | must be 0                                     |
//! | 8      | 4    | sender      | u32                                           |
//! | 12     | 8    | sequence    | u64, bit layout in [`crate::sequence`]        |
//! | 20     | 4    | payload_len | u32, must equal the bytes after the header    |
//!
//! Payloads by kind:
//!
//! | kind              | payload                                                              |
//! |-------------------|----------------------------------------------------------------------|
//! | 1 `Transitions`   | count u32, `count` × transition record                               |
//! | 2 `Weights`       | version u64, updates u64, num_actions u8, 3 reserved (0), len u32, `len` bytes |
//! | 3 `SampleRequest` | request_id u64, batch_size u32                                       |
//! | 4 `SampleBatch`   | request_id u64, count u32, `count` × (key u64, probability f64, weight f32, transition record) |
//! | 5 `Priorities`    | count u32, `count` × (key u64, priority f32)                         |
//!
//! Transition record ([`TRANSITION_BYTES`] = 544 bytes):
//!
//! | offset | size | field           | notes              |
//! |-------:|-----:|-----------------|--------------------|
//! | 0      | 256  | state           | 64 × f32           |
//! | 256    | 256  | next_state      | 64 × f32           |
//! | 512    | 4    | reward          | f32                |
//! | 516    | 1    | action          | u8, < num_actions  |
//! | 517    | 1    | done            | u8, 0 or 1         |
//! | 518    | 1    | bootstrap_steps | u8, ≥ 1            |
//! | 519    | 1    | prev_action     | u8, 0 = none, k + 1 = action k (< num_actions) |
//! | 520    | 4    | actor           | u32                |
//! | 524    | 4    | step            | u32                |
//! | 528    | 8    | episode         | u64                |
//! | 536    | 8    | policy_version  | u64                |
//!
//! Decoding checks, in order: the header (length, magic, version, kind, reserved byte), the
//! total size against [`Limits::max_bytes`], the declared payload length against the bytes
//! present, then the payload: item counts against [`Limits::max_items`] and against the bytes
//! present (before anything is allocated), flags, action range and finiteness of every float.
//! Decoding never panics.

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::transition::{LATENT_DIM, SampledTransition, Transition};

/// The four bytes every message starts with.
pub const MAGIC: [u8; 4] = *b"LDRV";
/// The wire version this build writes and accepts.
///
/// Version 2: byte 519 of a transition record, reserved (0) in version 1, holds the previous
/// action; 0 still means none, so the replay service's files of version-1 records read as
/// transitions without one.
pub const WIRE_VERSION: u16 = 2;
/// Size of the message header.
pub const HEADER_BYTES: usize = 24;
/// Size of one encoded [`Transition`].
pub const TRANSITION_BYTES: usize = 2 * LATENT_DIM * 4 + 4 + 4 + 4 + 4 + 8 + 8;
/// Size of one encoded [`SampledTransition`] (key, probability, weight, transition record).
pub const SAMPLED_TRANSITION_BYTES: usize = 8 + 8 + 4 + TRANSITION_BYTES;
/// Size of one encoded priority update (key u64, priority f32).
pub const PRIORITY_BYTES: usize = 8 + 4;
/// Size of a [`SampleRequest`] payload.
pub const SAMPLE_REQUEST_BYTES: usize = 8 + 4;
/// Size of the fixed part of a [`WeightsMsg`] payload (before the safetensors bytes).
pub const WEIGHTS_FIXED_BYTES: usize = 8 + 8 + 1 + 3 + 4;

/// One mebibyte.
const MIB: usize = 1 << 20;

/// What a message carries; the header's `kind` byte.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Kind {
    /// Actor → replay: a batch of transitions ([`TransitionBatch`]).
    Transitions = 1,
    /// Learner → actors: network weights ([`WeightsMsg`]).
    Weights = 2,
    /// Learner → replay: ask for a batch ([`SampleRequest`]).
    SampleRequest = 3,
    /// Replay → learner: the sampled batch ([`SampleBatch`]).
    SampleBatch = 4,
    /// Learner → replay: new priorities ([`PriorityUpdate`]).
    Priorities = 5,
}

impl Kind {
    /// Every kind, in wire order.
    pub const ALL: [Kind; 5] = [
        Kind::Transitions,
        Kind::Weights,
        Kind::SampleRequest,
        Kind::SampleBatch,
        Kind::Priorities,
    ];

    /// The kind for a header byte, if any.
    pub fn from_u8(byte: u8) -> Option<Kind> {
        match byte {
            1 => Some(Kind::Transitions),
            2 => Some(Kind::Weights),
            3 => Some(Kind::SampleRequest),
            4 => Some(Kind::SampleBatch),
            5 => Some(Kind::Priorities),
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
        }
    }
}

impl fmt::Display for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl TryFrom<u8> for Kind {
    type Error = WireError;

    fn try_from(byte: u8) -> Result<Kind, WireError> {
        Kind::from_u8(byte).ok_or(WireError::UnknownKind(byte))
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
}

/// A batch of transitions from one actor.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TransitionBatch {
    /// The transitions, in the order produced.
    pub transitions: Vec<Transition>,
}

/// Network weights broadcast by the learner.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct WeightsMsg {
    /// Policy version of these weights.
    pub version: u64,
    /// Gradient updates the learner had made when it published them.
    pub updates: u64,
    /// Size of the action set the network was built for.
    pub num_actions: u8,
    /// The weights as a safetensors file (validated by the receiver, not here).
    pub safetensors: Vec<u8>,
}

/// The learner asks the replay service for a batch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SampleRequest {
    /// Echoed in the [`SampleBatch`] that answers it.
    pub request_id: u64,
    /// How many transitions to sample.
    pub batch_size: u32,
}

/// The replay service's answer to a [`SampleRequest`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampleBatch {
    /// The `request_id` of the request answered.
    pub request_id: u64,
    /// The sampled transitions.
    pub items: Vec<SampledTransition>,
}

/// New priorities for replay items, by key.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PriorityUpdate {
    /// `(key, priority)` pairs.
    pub updates: Vec<(u64, f32)>,
}

/// Any message.
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    /// Kind 1.
    Transitions(TransitionBatch),
    /// Kind 2.
    Weights(WeightsMsg),
    /// Kind 3.
    SampleRequest(SampleRequest),
    /// Kind 4.
    SampleBatch(SampleBatch),
    /// Kind 5.
    Priorities(PriorityUpdate),
}

impl Message {
    /// The header kind of this message.
    pub fn kind(&self) -> Kind {
        match self {
            Message::Transitions(_) => Kind::Transitions,
            Message::Weights(_) => Kind::Weights,
            Message::SampleRequest(_) => Kind::SampleRequest,
            Message::SampleBatch(_) => Kind::SampleBatch,
            Message::Priorities(_) => Kind::Priorities,
        }
    }

    /// Size of the payload in bytes.
    pub fn payload_len(&self) -> usize {
        match self {
            Message::Transitions(m) => m.payload_len(),
            Message::Weights(m) => m.payload_len(),
            Message::SampleRequest(m) => m.payload_len(),
            Message::SampleBatch(m) => m.payload_len(),
            Message::Priorities(m) => m.payload_len(),
        }
    }

    /// Size of the whole encoded message (header and payload).
    pub fn encoded_len(&self) -> usize {
        HEADER_BYTES + self.payload_len()
    }

    fn write_payload(&self, out: &mut Vec<u8>) {
        match self {
            Message::Transitions(m) => m.write_payload(out),
            Message::Weights(m) => m.write_payload(out),
            Message::SampleRequest(m) => m.write_payload(out),
            Message::SampleBatch(m) => m.write_payload(out),
            Message::Priorities(m) => m.write_payload(out),
        }
    }
}

impl From<TransitionBatch> for Message {
    fn from(m: TransitionBatch) -> Message {
        Message::Transitions(m)
    }
}

impl From<WeightsMsg> for Message {
    fn from(m: WeightsMsg) -> Message {
        Message::Weights(m)
    }
}

impl From<SampleRequest> for Message {
    fn from(m: SampleRequest) -> Message {
        Message::SampleRequest(m)
    }
}

impl From<SampleBatch> for Message {
    fn from(m: SampleBatch) -> Message {
        Message::SampleBatch(m)
    }
}

impl From<PriorityUpdate> for Message {
    fn from(m: PriorityUpdate) -> Message {
        Message::Priorities(m)
    }
}

/// Bounds a decoder enforces on what it accepts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Size of the action set: a transition's `action` must be below it.
    pub num_actions: u8,
    /// Most items in one message (transitions, sampled items, priority pairs, and the
    /// `batch_size` of a sample request).
    pub max_items: usize,
    /// Most bytes in one message, header included.
    pub max_bytes: usize,
}

impl Default for Limits {
    /// Three actions, 65 536 items, 64 MiB.
    fn default() -> Limits {
        Limits {
            num_actions: 3,
            max_items: 65_536,
            max_bytes: 64 * MIB,
        }
    }
}

/// Why a message was rejected.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// Fewer bytes than a header.
    #[error("message too short: {len} bytes, the header alone is {HEADER_BYTES}")]
    TooShort {
        /// Bytes received.
        len: usize,
    },
    /// The first four bytes are not [`MAGIC`].
    #[error("bad magic {found:02x?}, expected \"LDRV\"")]
    BadMagic {
        /// The four bytes found.
        found: [u8; 4],
    },
    /// A wire version this build does not speak.
    #[error("unsupported wire version {found}, this build speaks {supported}")]
    UnsupportedVersion {
        /// Version in the header.
        found: u16,
        /// [`WIRE_VERSION`].
        supported: u16,
    },
    /// The header's kind byte names no [`Kind`].
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    /// A typed decoder got another kind of message.
    #[error("expected a {expected} message, got {found}")]
    WrongKind {
        /// The kind the decoder handles.
        expected: Kind,
        /// The kind in the header.
        found: Kind,
    },
    /// A declared length disagrees with the bytes present: in the header, `declared` is
    /// `payload_len` and `actual` the bytes after the header; inside a payload, `declared` is
    /// the size its counts imply and `actual` the payload's size (trailing bytes).
    #[error("length mismatch: {declared} bytes declared, {actual} present")]
    LengthMismatch {
        /// Length declared (or implied by counts).
        declared: usize,
        /// Length present.
        actual: usize,
    },
    /// The message is larger than [`Limits::max_bytes`].
    #[error("message of {len} bytes exceeds the limit of {max}")]
    TooLarge {
        /// Size of the message, header included.
        len: usize,
        /// [`Limits::max_bytes`].
        max: usize,
    },
    /// More items than [`Limits::max_items`].
    #[error("{count} items exceed the limit of {max}")]
    TooManyItems {
        /// Item count in the message.
        count: usize,
        /// [`Limits::max_items`].
        max: usize,
    },
    /// A NaN or infinity.
    #[error("non-finite {field} in item {index}")]
    NonFinite {
        /// The field (`state`, `next_state`, `reward`, `probability`, `weight`, `priority`).
        field: &'static str,
        /// Index of the item in the message.
        index: usize,
    },
    /// A transition's action is not in the action set.
    #[error("action {action} out of range for {num_actions} actions in item {index}")]
    ActionOutOfRange {
        /// The action found.
        action: u8,
        /// [`Limits::num_actions`].
        num_actions: u8,
        /// Index of the item in the message.
        index: usize,
    },
    /// A flag or reserved byte with a value it may not have (`done` not 0/1, a reserved byte
    /// not 0, `bootstrap_steps` 0).
    #[error("bad {field} value {value} in item {index}")]
    BadFlag {
        /// The field (`header.reserved`, `done`, `bootstrap_steps`, `prev_action` (above
        /// `num_actions`), `weights.reserved`).
        field: &'static str,
        /// The value found.
        value: u8,
        /// Index of the item in the message (0 for fields outside an item list).
        index: usize,
    },
    /// The payload ends before what its counts or lengths announce.
    #[error("payload truncated: {needed} bytes needed, {available} present")]
    Truncated {
        /// Payload bytes the counts imply (saturating).
        needed: usize,
        /// Payload bytes present.
        available: usize,
    },
}

impl WireError {
    /// A stable snake_case name of the variant, for counters ([`WireStats`]).
    pub fn reason(&self) -> &'static str {
        match self {
            WireError::TooShort { .. } => "too_short",
            WireError::BadMagic { .. } => "bad_magic",
            WireError::UnsupportedVersion { .. } => "unsupported_version",
            WireError::UnknownKind(_) => "unknown_kind",
            WireError::WrongKind { .. } => "wrong_kind",
            WireError::LengthMismatch { .. } => "length_mismatch",
            WireError::TooLarge { .. } => "too_large",
            WireError::TooManyItems { .. } => "too_many_items",
            WireError::NonFinite { .. } => "non_finite",
            WireError::ActionOutOfRange { .. } => "action_out_of_range",
            WireError::BadFlag { .. } => "bad_flag",
            WireError::Truncated { .. } => "truncated",
        }
    }
}

/// Counters of decoded messages for a service's status JSON.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct WireStats {
    /// Messages that decoded.
    pub accepted: u64,
    /// Messages rejected, all reasons together.
    pub rejected: u64,
    /// Rejections by [`WireError::reason`].
    pub rejected_by_reason: BTreeMap<String, u64>,
}

impl WireStats {
    /// Counts one accepted message.
    pub fn accept(&mut self) {
        self.accepted += 1;
    }

    /// Counts one rejected message under its reason.
    pub fn reject(&mut self, err: &WireError) {
        self.reject_many(err.reason(), 1);
    }

    /// Counts one message that decoded but cannot be used, under `reason` (e.g.
    /// `actor_mismatch`, `stale_request`).
    pub fn reject_as(&mut self, reason: &str) {
        self.reject_many(reason, 1);
    }

    /// Counts `n` messages dropped, or refused, under `reason` (e.g. `queue_full`).
    pub fn reject_many(&mut self, reason: &str, n: u64) {
        self.rejected += n;
        *self
            .rejected_by_reason
            .entry(reason.to_owned())
            .or_insert(0) += n;
    }

    /// Counts a decoding result: accepted if `Ok`, rejected by reason if `Err`.
    pub fn record<T>(&mut self, result: &Result<T, WireError>) {
        match result {
            Ok(_) => self.accept(),
            Err(e) => self.reject(e),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Encoding

trait Payload {
    const KIND: Kind;
    fn write_payload(&self, out: &mut Vec<u8>);
    fn read_payload(r: &mut Reader<'_>, limits: &Limits) -> Result<Self, WireError>
    where
        Self: Sized;
}

/// Encodes `message` (header and payload) into one exactly-sized allocation.
///
/// The encoder does not validate: a message with non-finite floats, an out-of-range action or
/// `bootstrap_steps == 0` is written as given and rejected by the decoder.
///
/// # Panics
///
/// If the payload is larger than `u32::MAX` bytes or a list has more than `u32::MAX` items.
pub fn encode(sender: u32, sequence: u64, message: &Message) -> Vec<u8> {
    let payload_len = message.payload_len();
    let mut out = start(message.kind(), sender, sequence, payload_len);
    message.write_payload(&mut out);
    debug_assert_eq!(out.len(), HEADER_BYTES + payload_len);
    out
}

/// Encodes a transition batch from a slice, without building a [`Message`]; the bytes equal
/// `encode(sender, sequence, &Message::Transitions(..))`.
///
/// # Panics
///
/// As [`encode`].
pub fn encode_transitions(sender: u32, sequence: u64, transitions: &[Transition]) -> Vec<u8> {
    let mut out = Vec::new();
    encode_transitions_into(&mut out, sender, sequence, transitions);
    out
}

/// As [`encode_transitions`], into `out` (cleared first): no allocation when `out` already has
/// the capacity.
///
/// # Panics
///
/// As [`encode`].
pub fn encode_transitions_into(
    out: &mut Vec<u8>,
    sender: u32,
    sequence: u64,
    transitions: &[Transition],
) {
    let payload_len = transitions_payload_len(transitions.len());
    out.clear();
    out.reserve(HEADER_BYTES + payload_len);
    write_header(out, Kind::Transitions, sender, sequence, payload_len);
    write_transitions(transitions, out);
    debug_assert_eq!(out.len(), HEADER_BYTES + payload_len);
}

fn start(kind: Kind, sender: u32, sequence: u64, payload_len: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES + payload_len);
    write_header(&mut out, kind, sender, sequence, payload_len);
    out
}

fn write_header(out: &mut Vec<u8>, kind: Kind, sender: u32, sequence: u64, payload_len: usize) {
    let declared = u32::try_from(payload_len).expect("wire payload larger than u32::MAX bytes");
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&WIRE_VERSION.to_le_bytes());
    out.push(kind as u8);
    out.push(0);
    out.extend_from_slice(&sender.to_le_bytes());
    out.extend_from_slice(&sequence.to_le_bytes());
    out.extend_from_slice(&declared.to_le_bytes());
}

fn put_count(out: &mut Vec<u8>, count: usize) {
    let count = u32::try_from(count).expect("wire list longer than u32::MAX items");
    out.extend_from_slice(&count.to_le_bytes());
}

fn put_f32s(out: &mut Vec<u8>, xs: &[f32]) {
    for x in xs {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Appends one transition record ([`TRANSITION_BYTES`], the layout in the table above): the one
/// definition of a transition's bytes, used on the wire and in the replay service's files.
pub fn put_transition(out: &mut Vec<u8>, t: &Transition) {
    write_transition(t, out);
}

/// Reads one transition record written by [`put_transition`]: exactly [`TRANSITION_BYTES`]
/// bytes, checked as on the wire (flags, the action below `num_actions`, finite floats).
pub fn read_transition_record(bytes: &[u8], num_actions: u8) -> Result<Transition, WireError> {
    if bytes.len() != TRANSITION_BYTES {
        return Err(WireError::LengthMismatch {
            declared: TRANSITION_BYTES,
            actual: bytes.len(),
        });
    }
    let limits = Limits {
        num_actions,
        ..Limits::default()
    };
    read_transition(&mut Reader::new(bytes), &limits, 0)
}

fn write_transition(t: &Transition, out: &mut Vec<u8>) {
    put_f32s(out, &t.state);
    put_f32s(out, &t.next_state);
    out.extend_from_slice(&t.reward.to_le_bytes());
    out.push(t.action);
    out.push(u8::from(t.done));
    out.push(t.bootstrap_steps);
    out.push(t.prev_action.map_or(0, |a| a + 1));
    out.extend_from_slice(&t.actor.to_le_bytes());
    out.extend_from_slice(&t.step.to_le_bytes());
    out.extend_from_slice(&t.episode.to_le_bytes());
    out.extend_from_slice(&t.policy_version.to_le_bytes());
}

fn transitions_payload_len(count: usize) -> usize {
    4 + count * TRANSITION_BYTES
}

fn write_transitions(transitions: &[Transition], out: &mut Vec<u8>) {
    put_count(out, transitions.len());
    for t in transitions {
        write_transition(t, out);
    }
}

impl TransitionBatch {
    /// Size of the encoded payload.
    pub fn payload_len(&self) -> usize {
        transitions_payload_len(self.transitions.len())
    }
}

impl Payload for TransitionBatch {
    const KIND: Kind = Kind::Transitions;

    fn write_payload(&self, out: &mut Vec<u8>) {
        write_transitions(&self.transitions, out);
    }

    fn read_payload(r: &mut Reader<'_>, limits: &Limits) -> Result<Self, WireError> {
        let count = r.count(limits, TRANSITION_BYTES)?;
        let mut transitions = Vec::with_capacity(count);
        for index in 0..count {
            transitions.push(read_transition(r, limits, index)?);
        }
        Ok(TransitionBatch { transitions })
    }
}

impl WeightsMsg {
    /// Size of the encoded payload.
    pub fn payload_len(&self) -> usize {
        WEIGHTS_FIXED_BYTES + self.safetensors.len()
    }
}

impl Payload for WeightsMsg {
    const KIND: Kind = Kind::Weights;

    fn write_payload(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.version.to_le_bytes());
        out.extend_from_slice(&self.updates.to_le_bytes());
        out.push(self.num_actions);
        out.extend_from_slice(&[0; 3]);
        put_count(out, self.safetensors.len());
        out.extend_from_slice(&self.safetensors);
    }

    fn read_payload(r: &mut Reader<'_>, _limits: &Limits) -> Result<Self, WireError> {
        r.need(WEIGHTS_FIXED_BYTES)?;
        let version = r.u64()?;
        let updates = r.u64()?;
        let num_actions = r.u8()?;
        for _ in 0..3 {
            let value = r.u8()?;
            if value != 0 {
                return Err(WireError::BadFlag {
                    field: "weights.reserved",
                    value,
                    index: 0,
                });
            }
        }
        let len = widen(r.u32()?);
        // `bytes` checks the length before `to_vec` allocates.
        let safetensors = r.bytes(len)?.to_vec();
        Ok(WeightsMsg {
            version,
            updates,
            num_actions,
            safetensors,
        })
    }
}

impl SampleRequest {
    /// Size of the encoded payload.
    pub fn payload_len(&self) -> usize {
        SAMPLE_REQUEST_BYTES
    }
}

impl Payload for SampleRequest {
    const KIND: Kind = Kind::SampleRequest;

    fn write_payload(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.request_id.to_le_bytes());
        out.extend_from_slice(&self.batch_size.to_le_bytes());
    }

    fn read_payload(r: &mut Reader<'_>, limits: &Limits) -> Result<Self, WireError> {
        r.need(SAMPLE_REQUEST_BYTES)?;
        let request_id = r.u64()?;
        let batch_size = r.u32()?;
        if widen(batch_size) > limits.max_items {
            return Err(WireError::TooManyItems {
                count: widen(batch_size),
                max: limits.max_items,
            });
        }
        Ok(SampleRequest {
            request_id,
            batch_size,
        })
    }
}

impl SampleBatch {
    /// Size of the encoded payload.
    pub fn payload_len(&self) -> usize {
        8 + 4 + self.items.len() * SAMPLED_TRANSITION_BYTES
    }
}

impl Payload for SampleBatch {
    const KIND: Kind = Kind::SampleBatch;

    fn write_payload(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.request_id.to_le_bytes());
        put_count(out, self.items.len());
        for item in &self.items {
            out.extend_from_slice(&item.key.to_le_bytes());
            out.extend_from_slice(&item.probability.to_le_bytes());
            out.extend_from_slice(&item.weight.to_le_bytes());
            write_transition(&item.transition, out);
        }
    }

    fn read_payload(r: &mut Reader<'_>, limits: &Limits) -> Result<Self, WireError> {
        r.need(8)?;
        let request_id = r.u64()?;
        let count = r.count(limits, SAMPLED_TRANSITION_BYTES)?;
        let mut items = Vec::with_capacity(count);
        for index in 0..count {
            let key = r.u64()?;
            let probability = r.f64()?;
            if !probability.is_finite() {
                return Err(WireError::NonFinite {
                    field: "probability",
                    index,
                });
            }
            let weight = r.f32()?;
            if !weight.is_finite() {
                return Err(WireError::NonFinite {
                    field: "weight",
                    index,
                });
            }
            let transition = read_transition(r, limits, index)?;
            items.push(SampledTransition {
                key,
                probability,
                weight,
                transition,
            });
        }
        Ok(SampleBatch { request_id, items })
    }
}

impl PriorityUpdate {
    /// Size of the encoded payload.
    pub fn payload_len(&self) -> usize {
        4 + self.updates.len() * PRIORITY_BYTES
    }
}

impl Payload for PriorityUpdate {
    const KIND: Kind = Kind::Priorities;

    fn write_payload(&self, out: &mut Vec<u8>) {
        put_count(out, self.updates.len());
        for (key, priority) in &self.updates {
            out.extend_from_slice(&key.to_le_bytes());
            out.extend_from_slice(&priority.to_le_bytes());
        }
    }

    fn read_payload(r: &mut Reader<'_>, limits: &Limits) -> Result<Self, WireError> {
        let count = r.count(limits, PRIORITY_BYTES)?;
        let mut updates = Vec::with_capacity(count);
        for index in 0..count {
            let key = r.u64()?;
            let priority = r.f32()?;
            if !priority.is_finite() {
                return Err(WireError::NonFinite {
                    field: "priority",
                    index,
                });
            }
            updates.push((key, priority));
        }
        Ok(PriorityUpdate { updates })
    }
}

// ---------------------------------------------------------------------------------------------
// Decoding

/// u32 → usize without a cast that could truncate (saturates on 16-bit targets).
fn widen(x: u32) -> usize {
    usize::try_from(x).unwrap_or(usize::MAX)
}

/// A cursor over a payload; every read is bounds-checked.
struct Reader<'a> {
    rest: &'a [u8],
    /// Payload size, for error messages.
    total: usize,
}

impl<'a> Reader<'a> {
    fn new(payload: &'a [u8]) -> Self {
        Reader {
            rest: payload,
            total: payload.len(),
        }
    }

    fn consumed(&self) -> usize {
        self.total - self.rest.len()
    }

    /// Fails with `Truncated` unless `n` more bytes are present.
    fn need(&self, n: usize) -> Result<(), WireError> {
        if self.rest.len() < n {
            Err(WireError::Truncated {
                needed: self.consumed().saturating_add(n),
                available: self.total,
            })
        } else {
            Ok(())
        }
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], WireError> {
        self.need(N)?;
        let (head, rest) = self
            .rest
            .split_first_chunk::<N>()
            .ok_or(WireError::Truncated {
                needed: N,
                available: 0,
            })?;
        self.rest = rest;
        Ok(*head)
    }

    fn bytes(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        self.need(n)?;
        let (head, rest) = self.rest.split_at(n);
        self.rest = rest;
        Ok(head)
    }

    fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.array::<1>()?[0])
    }

    fn u32(&mut self) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn u64(&mut self) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    fn f32(&mut self) -> Result<f32, WireError> {
        Ok(f32::from_le_bytes(self.array()?))
    }

    fn f64(&mut self) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.array()?))
    }

    /// Reads a u32 item count and checks it against `max_items` and against the bytes left,
    /// which must be exactly `count * item_bytes` (every list ends its payload). Nothing is
    /// allocated before these checks pass.
    fn count(&mut self, limits: &Limits, item_bytes: usize) -> Result<usize, WireError> {
        let count = widen(self.u32()?);
        if count > limits.max_items {
            return Err(WireError::TooManyItems {
                count,
                max: limits.max_items,
            });
        }
        let list = count.saturating_mul(item_bytes);
        self.need(list)?;
        if self.rest.len() > list {
            return Err(WireError::LengthMismatch {
                declared: self.consumed() + list,
                actual: self.total,
            });
        }
        Ok(count)
    }

    fn latent(
        &mut self,
        field: &'static str,
        index: usize,
    ) -> Result<[f32; LATENT_DIM], WireError> {
        let raw = self.bytes(LATENT_DIM * 4)?;
        let mut out = [0.0f32; LATENT_DIM];
        for (x, chunk) in out.iter_mut().zip(raw.chunks_exact(4)) {
            let mut b = [0u8; 4];
            b.copy_from_slice(chunk);
            *x = f32::from_le_bytes(b);
            if !x.is_finite() {
                return Err(WireError::NonFinite { field, index });
            }
        }
        Ok(out)
    }
}

fn flag(field: &'static str, value: u8, index: usize) -> WireError {
    WireError::BadFlag {
        field,
        value,
        index,
    }
}

fn read_transition(
    r: &mut Reader<'_>,
    limits: &Limits,
    index: usize,
) -> Result<Transition, WireError> {
    r.need(TRANSITION_BYTES)?;
    let state = r.latent("state", index)?;
    let next_state = r.latent("next_state", index)?;
    let reward = r.f32()?;
    if !reward.is_finite() {
        return Err(WireError::NonFinite {
            field: "reward",
            index,
        });
    }
    let action = r.u8()?;
    if action >= limits.num_actions {
        return Err(WireError::ActionOutOfRange {
            action,
            num_actions: limits.num_actions,
            index,
        });
    }
    let done = match r.u8()? {
        0 => false,
        1 => true,
        value => return Err(flag("done", value, index)),
    };
    let bootstrap_steps = r.u8()?;
    if bootstrap_steps == 0 {
        return Err(flag("bootstrap_steps", 0, index));
    }
    let prev_action = match r.u8()? {
        0 => None,
        value if value - 1 < limits.num_actions => Some(value - 1),
        value => return Err(flag("prev_action", value, index)),
    };
    let actor = r.u32()?;
    let step = r.u32()?;
    let episode = r.u64()?;
    let policy_version = r.u64()?;
    Ok(Transition {
        state,
        action,
        prev_action,
        reward,
        next_state,
        done,
        bootstrap_steps,
        actor,
        episode,
        step,
        policy_version,
    })
}

/// Checks the header and the lengths and returns it with the payload, without decoding the
/// payload (for routing by kind).
pub fn decode_header<'a>(
    bytes: &'a [u8],
    limits: &Limits,
) -> Result<(Header, &'a [u8]), WireError> {
    let Some((head, payload)) = bytes.split_first_chunk::<HEADER_BYTES>() else {
        return Err(WireError::TooShort { len: bytes.len() });
    };
    // Fixed offsets inside a 24-byte array: these indexings cannot fail.
    let le = |at: usize| -> [u8; 8] { std::array::from_fn(|i| head[at + i]) };
    let magic = [head[0], head[1], head[2], head[3]];
    if magic != MAGIC {
        return Err(WireError::BadMagic { found: magic });
    }
    let version = u16::from_le_bytes([head[4], head[5]]);
    if version != WIRE_VERSION {
        return Err(WireError::UnsupportedVersion {
            found: version,
            supported: WIRE_VERSION,
        });
    }
    let kind = Kind::try_from(head[6])?;
    if head[7] != 0 {
        return Err(flag("header.reserved", head[7], 0));
    }
    let sender = u32::from_le_bytes([head[8], head[9], head[10], head[11]]);
    let sequence = u64::from_le_bytes(le(12));
    let declared = widen(u32::from_le_bytes([head[20], head[21], head[22], head[23]]));
    if bytes.len() > limits.max_bytes {
        return Err(WireError::TooLarge {
            len: bytes.len(),
            max: limits.max_bytes,
        });
    }
    if declared != payload.len() {
        return Err(WireError::LengthMismatch {
            declared,
            actual: payload.len(),
        });
    }
    Ok((
        Header {
            kind,
            sender,
            sequence,
        },
        payload,
    ))
}

fn read_all<P: Payload>(payload: &[u8], limits: &Limits) -> Result<P, WireError> {
    let mut r = Reader::new(payload);
    let message = P::read_payload(&mut r, limits)?;
    if !r.rest.is_empty() {
        return Err(WireError::LengthMismatch {
            declared: r.consumed(),
            actual: r.total,
        });
    }
    Ok(message)
}

fn decode_typed<P: Payload>(bytes: &[u8], limits: &Limits) -> Result<(Header, P), WireError> {
    let (header, payload) = decode_header(bytes, limits)?;
    if header.kind != P::KIND {
        return Err(WireError::WrongKind {
            expected: P::KIND,
            found: header.kind,
        });
    }
    Ok((header, read_all(payload, limits)?))
}

/// Decodes and validates any message.
pub fn decode(bytes: &[u8], limits: &Limits) -> Result<(Header, Message), WireError> {
    let (header, payload) = decode_header(bytes, limits)?;
    let message = match header.kind {
        Kind::Transitions => Message::Transitions(read_all(payload, limits)?),
        Kind::Weights => Message::Weights(read_all(payload, limits)?),
        Kind::SampleRequest => Message::SampleRequest(read_all(payload, limits)?),
        Kind::SampleBatch => Message::SampleBatch(read_all(payload, limits)?),
        Kind::Priorities => Message::Priorities(read_all(payload, limits)?),
    };
    Ok((header, message))
}

/// Decodes a [`Kind::Transitions`] message; any other kind is `WrongKind`.
pub fn decode_transitions(
    bytes: &[u8],
    limits: &Limits,
) -> Result<(Header, TransitionBatch), WireError> {
    decode_typed(bytes, limits)
}

/// Decodes a [`Kind::Weights`] message; any other kind is `WrongKind`.
pub fn decode_weights(bytes: &[u8], limits: &Limits) -> Result<(Header, WeightsMsg), WireError> {
    decode_typed(bytes, limits)
}

/// Decodes a [`Kind::SampleRequest`] message; any other kind is `WrongKind`.
pub fn decode_sample_request(
    bytes: &[u8],
    limits: &Limits,
) -> Result<(Header, SampleRequest), WireError> {
    decode_typed(bytes, limits)
}

/// Decodes a [`Kind::SampleBatch`] message; any other kind is `WrongKind`.
pub fn decode_sample_batch(
    bytes: &[u8],
    limits: &Limits,
) -> Result<(Header, SampleBatch), WireError> {
    decode_typed(bytes, limits)
}

/// Decodes a [`Kind::Priorities`] message; any other kind is `WrongKind`.
pub fn decode_priorities(
    bytes: &[u8],
    limits: &Limits,
) -> Result<(Header, PriorityUpdate), WireError> {
    decode_typed(bytes, limits)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn config(cases: u32) -> ProptestConfig {
        ProptestConfig {
            cases,
            // Keep failures out of the source tree; the failing input is printed instead.
            failure_persistence: None,
            ..ProptestConfig::default()
        }
    }

    fn finite_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            -1.0e3f32..1.0e3f32,
            prop::num::f32::NORMAL | prop::num::f32::SUBNORMAL | prop::num::f32::ZERO,
        ]
    }

    fn finite_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            0.0f64..1.0f64,
            prop::num::f64::NORMAL | prop::num::f64::SUBNORMAL | prop::num::f64::ZERO,
        ]
    }

    fn latent() -> impl Strategy<Value = [f32; LATENT_DIM]> {
        prop::collection::vec(finite_f32(), LATENT_DIM)
            .prop_map(|v| <[f32; LATENT_DIM]>::try_from(v).expect("LATENT_DIM floats"))
    }

    fn transition() -> impl Strategy<Value = Transition> {
        (
            latent(),
            latent(),
            finite_f32(),
            (0u8..3, prop::option::of(0u8..3)),
            any::<bool>(),
            1u8..=u8::MAX,
            any::<u32>(),
            any::<u64>(),
            any::<u32>(),
            any::<u64>(),
        )
            .prop_map(
                |(
                    state,
                    next_state,
                    reward,
                    (action, prev_action),
                    done,
                    bootstrap_steps,
                    actor,
                    episode,
                    step,
                    policy_version,
                )| Transition {
                    state,
                    action,
                    prev_action,
                    reward,
                    next_state,
                    done,
                    bootstrap_steps,
                    actor,
                    episode,
                    step,
                    policy_version,
                },
            )
    }

    fn sampled() -> impl Strategy<Value = SampledTransition> {
        (any::<u64>(), finite_f64(), finite_f32(), transition()).prop_map(
            |(key, probability, weight, transition)| SampledTransition {
                key,
                probability,
                weight,
                transition,
            },
        )
    }

    fn transition_batch(max: usize) -> impl Strategy<Value = TransitionBatch> {
        prop::collection::vec(transition(), 0..=max)
            .prop_map(|transitions| TransitionBatch { transitions })
    }

    fn weights_msg() -> impl Strategy<Value = WeightsMsg> {
        (
            any::<u64>(),
            any::<u64>(),
            any::<u8>(),
            prop::collection::vec(any::<u8>(), 0..256),
        )
            .prop_map(|(version, updates, num_actions, safetensors)| WeightsMsg {
                version,
                updates,
                num_actions,
                safetensors,
            })
    }

    fn sample_request() -> impl Strategy<Value = SampleRequest> {
        (any::<u64>(), 0u32..=65_536).prop_map(|(request_id, batch_size)| SampleRequest {
            request_id,
            batch_size,
        })
    }

    fn sample_batch(max: usize) -> impl Strategy<Value = SampleBatch> {
        (any::<u64>(), prop::collection::vec(sampled(), 0..=max))
            .prop_map(|(request_id, items)| SampleBatch { request_id, items })
    }

    fn priority_update() -> impl Strategy<Value = PriorityUpdate> {
        prop::collection::vec((any::<u64>(), finite_f32()), 0..64)
            .prop_map(|updates| PriorityUpdate { updates })
    }

    /// Any message, lists kept short so that quadratic tests (every prefix) stay fast.
    fn message() -> impl Strategy<Value = Message> {
        prop_oneof![
            transition_batch(3).prop_map(Message::from),
            weights_msg().prop_map(Message::from),
            sample_request().prop_map(Message::from),
            sample_batch(3).prop_map(Message::from),
            priority_update().prop_map(Message::from),
        ]
    }

    /// Decodes with `decode` and with the typed helper for the message's kind.
    fn decode_both(
        bytes: &[u8],
        limits: &Limits,
        kind: Kind,
    ) -> Result<(Header, Message), WireError> {
        let typed = match kind {
            Kind::Transitions => decode_transitions(bytes, limits).map(|(h, m)| (h, m.into())),
            Kind::Weights => decode_weights(bytes, limits).map(|(h, m)| (h, m.into())),
            Kind::SampleRequest => decode_sample_request(bytes, limits).map(|(h, m)| (h, m.into())),
            Kind::SampleBatch => decode_sample_batch(bytes, limits).map(|(h, m)| (h, m.into())),
            Kind::Priorities => decode_priorities(bytes, limits).map(|(h, m)| (h, m.into())),
        };
        let generic = decode(bytes, limits);
        assert_eq!(typed, generic, "typed helper and decode disagree");
        generic
    }

    fn check_round_trip(sender: u32, sequence: u64, message: Message) -> Result<(), TestCaseError> {
        let bytes = encode(sender, sequence, &message);
        prop_assert_eq!(bytes.len(), message.encoded_len());
        prop_assert_eq!(bytes.capacity(), bytes.len());
        let (header, decoded) = decode_both(&bytes, &Limits::default(), message.kind())?;
        prop_assert_eq!(
            header,
            Header {
                kind: message.kind(),
                sender,
                sequence
            }
        );
        prop_assert_eq!(&decoded, &message);
        // Canonical: re-encoding gives the same bytes.
        prop_assert_eq!(encode(sender, sequence, &decoded), bytes);
        Ok(())
    }

    /// A header for `kind` declaring `payload_len`, followed by `payload`.
    fn frame(kind: u8, payload: &[u8], payload_len: u32) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&WIRE_VERSION.to_le_bytes());
        out.push(kind);
        out.push(0);
        out.extend_from_slice(&7u32.to_le_bytes());
        out.extend_from_slice(&9u64.to_le_bytes());
        out.extend_from_slice(&payload_len.to_le_bytes());
        out.extend_from_slice(payload);
        out
    }

    fn reframe(kind: Kind, payload: &[u8]) -> Vec<u8> {
        frame(kind as u8, payload, u32::try_from(payload.len()).unwrap())
    }

    #[derive(Clone, Copy, Debug)]
    enum Poison {
        State(usize),
        NextState(usize),
        Reward,
        Probability,
        Weight,
    }

    fn poison() -> impl Strategy<Value = (Poison, f32)> {
        let field = prop_oneof![
            (0..LATENT_DIM).prop_map(Poison::State),
            (0..LATENT_DIM).prop_map(Poison::NextState),
            Just(Poison::Reward),
            Just(Poison::Probability),
            Just(Poison::Weight),
        ];
        let value = prop_oneof![
            Just(f32::NAN),
            Just(-f32::NAN),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            // A NaN with a payload.
            Just(f32::from_bits(0x7f80_0001)),
        ];
        (field, value)
    }

    fn poison_transition(t: &mut Transition, field: Poison, value: f32) -> &'static str {
        match field {
            Poison::State(i) => {
                t.state[i] = value;
                "state"
            }
            Poison::NextState(i) => {
                t.next_state[i] = value;
                "next_state"
            }
            _ => {
                t.reward = value;
                "reward"
            }
        }
    }

    proptest! {
        #![proptest_config(config(48))]

        #[test]
        fn transitions_round_trip(sender: u32, sequence: u64, batch in transition_batch(8)) {
            let bytes = encode_transitions(sender, sequence, &batch.transitions);
            prop_assert_eq!(&bytes, &encode(sender, sequence, &Message::from(batch.clone())));
            check_round_trip(sender, sequence, batch.into())?;
        }

        #[test]
        fn weights_round_trip(sender: u32, sequence: u64, msg in weights_msg()) {
            check_round_trip(sender, sequence, msg.into())?;
        }

        #[test]
        fn sample_request_round_trips(sender: u32, sequence: u64, msg in sample_request()) {
            check_round_trip(sender, sequence, msg.into())?;
        }

        #[test]
        fn sample_batch_round_trips(sender: u32, sequence: u64, msg in sample_batch(8)) {
            check_round_trip(sender, sequence, msg.into())?;
        }

        #[test]
        fn priorities_round_trip(sender: u32, sequence: u64, msg in priority_update()) {
            check_round_trip(sender, sequence, msg.into())?;
        }

        #[test]
        fn every_prefix_is_rejected(msg in message()) {
            let bytes = encode(1, 2, &msg);
            let limits = Limits::default();
            for n in 0..bytes.len() {
                let err = decode_both(&bytes[..n], &limits, msg.kind()).unwrap_err();
                if n < HEADER_BYTES {
                    prop_assert_eq!(err, WireError::TooShort { len: n });
                } else {
                    prop_assert_eq!(
                        err,
                        WireError::LengthMismatch { declared: msg.payload_len(), actual: n - HEADER_BYTES }
                    );
                }
            }
        }

        /// A truncated payload behind a header that agrees with it: the payload decoder itself
        /// must notice.
        #[test]
        fn every_payload_prefix_is_truncated(msg in message()) {
            let bytes = encode(1, 2, &msg);
            let payload = &bytes[HEADER_BYTES..];
            for n in 0..payload.len() {
                let err = decode_both(&reframe(msg.kind(), &payload[..n]), &Limits::default(), msg.kind())
                    .unwrap_err();
                prop_assert!(matches!(err, WireError::Truncated { available, .. } if available == n), "{err:?}");
            }
        }

        #[test]
        fn trailing_bytes_are_rejected(msg in message(), extra in prop::collection::vec(any::<u8>(), 1..16)) {
            let mut bytes = encode(1, 2, &msg);
            bytes.extend_from_slice(&extra);
            let len = msg.payload_len();
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), msg.kind()).unwrap_err(),
                WireError::LengthMismatch { declared: len, actual: len + extra.len() }
            );
            // The same, with a header that covers the trailing bytes.
            let fixed = reframe(msg.kind(), &bytes[HEADER_BYTES..]);
            prop_assert_eq!(
                decode_both(&fixed, &Limits::default(), msg.kind()).unwrap_err(),
                WireError::LengthMismatch { declared: len, actual: len + extra.len() }
            );
        }

        #[test]
        fn over_max_bytes_is_too_large(msg in message()) {
            let bytes = encode(1, 2, &msg);
            let mut limits = Limits { max_bytes: bytes.len(), ..Limits::default() };
            prop_assert!(decode_both(&bytes, &limits, msg.kind()).is_ok());
            limits.max_bytes = bytes.len() - 1;
            prop_assert_eq!(
                decode_both(&bytes, &limits, msg.kind()).unwrap_err(),
                WireError::TooLarge { len: bytes.len(), max: bytes.len() - 1 }
            );
        }

        #[test]
        fn wrong_version_is_rejected(msg in message(), version in any::<u16>().prop_filter("not ours", |v| *v != WIRE_VERSION)) {
            let mut bytes = encode(1, 2, &msg);
            bytes[4..6].copy_from_slice(&version.to_le_bytes());
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), msg.kind()).unwrap_err(),
                WireError::UnsupportedVersion { found: version, supported: WIRE_VERSION }
            );
        }

        #[test]
        fn wrong_magic_is_rejected(msg in message(), at in 0usize..4, flip in 1u8..=u8::MAX) {
            let mut bytes = encode(1, 2, &msg);
            bytes[at] ^= flip;
            let found = [bytes[0], bytes[1], bytes[2], bytes[3]];
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), msg.kind()).unwrap_err(),
                WireError::BadMagic { found }
            );
        }

        #[test]
        fn unknown_kind_is_rejected(msg in message(), kind in any::<u8>().prop_filter("unknown", |k| Kind::from_u8(*k).is_none())) {
            let mut bytes = encode(1, 2, &msg);
            bytes[6] = kind;
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), msg.kind()).unwrap_err(),
                WireError::UnknownKind(kind)
            );
        }

        #[test]
        fn header_reserved_byte_must_be_zero(msg in message(), value in 1u8..=u8::MAX) {
            let mut bytes = encode(1, 2, &msg);
            bytes[7] = value;
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), msg.kind()).unwrap_err(),
                WireError::BadFlag { field: "header.reserved", value, index: 0 }
            );
        }

        #[test]
        fn poisoned_transition_float_is_non_finite(
            mut batch in transition_batch(6).prop_filter("non-empty", |b| !b.transitions.is_empty()),
            pick in any::<prop::sample::Index>(),
            (field, value) in poison(),
        ) {
            let index = pick.index(batch.transitions.len());
            let name = poison_transition(&mut batch.transitions[index], field, value);
            let bytes = encode_transitions(3, 4, &batch.transitions);
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), Kind::Transitions).unwrap_err(),
                WireError::NonFinite { field: name, index }
            );
        }

        #[test]
        fn poisoned_sampled_float_is_non_finite(
            mut batch in sample_batch(6).prop_filter("non-empty", |b| !b.items.is_empty()),
            pick in any::<prop::sample::Index>(),
            (field, value) in poison(),
        ) {
            let index = pick.index(batch.items.len());
            let item = &mut batch.items[index];
            let name = match field {
                Poison::Probability => {
                    item.probability = f64::from(value);
                    "probability"
                }
                Poison::Weight => {
                    item.weight = value;
                    "weight"
                }
                _ => poison_transition(&mut item.transition, field, value),
            };
            let bytes = encode(3, 4, &batch.into());
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), Kind::SampleBatch).unwrap_err(),
                WireError::NonFinite { field: name, index }
            );
        }

        #[test]
        fn poisoned_priority_is_non_finite(
            mut msg in priority_update().prop_filter("non-empty", |m| !m.updates.is_empty()),
            pick in any::<prop::sample::Index>(),
            (_, value) in poison(),
        ) {
            let index = pick.index(msg.updates.len());
            msg.updates[index].1 = value;
            let bytes = encode(3, 4, &msg.into());
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), Kind::Priorities).unwrap_err(),
                WireError::NonFinite { field: "priority", index }
            );
        }

        #[test]
        fn out_of_range_action_is_rejected(
            mut batch in transition_batch(4).prop_filter("non-empty", |b| !b.transitions.is_empty()),
            pick in any::<prop::sample::Index>(),
            num_actions in 1u8..=u8::MAX,
            // Half the cases sit on the boundary `action == num_actions`.
            excess in prop_oneof![Just(0u8), any::<u8>()],
        ) {
            let index = pick.index(batch.transitions.len());
            let action = num_actions.saturating_add(excess);
            // Every other field in range for `num_actions` (as small as 1): the action at
            // `index` is the only fault.
            for t in &mut batch.transitions {
                t.action = 0;
                t.prev_action = t.prev_action.map(|_| 0);
            }
            batch.transitions[index].action = action;
            let limits = Limits { num_actions, ..Limits::default() };
            let bytes = encode(3, 4, &batch.clone().into());
            prop_assert_eq!(
                decode_both(&bytes, &limits, Kind::Transitions).unwrap_err(),
                WireError::ActionOutOfRange { action, num_actions, index }
            );
            // The largest valid action is accepted.
            batch.transitions[index].action = num_actions - 1;
            prop_assert!(decode_both(&encode(3, 4, &batch.into()), &limits, Kind::Transitions).is_ok());
        }

        /// Pokes the flag bytes of a transition record (offsets 517–519) in both list kinds.
        #[test]
        fn bad_flags_are_rejected(
            batch in transition_batch(4).prop_filter("non-empty", |b| !b.transitions.is_empty()),
            pick in any::<prop::sample::Index>(),
            which in 0usize..3,
            value in 2u8..=u8::MAX,
            sampled_kind: bool,
        ) {
            let index = pick.index(batch.transitions.len());
            let (field, offset, value) = match which {
                0 => ("done", 517, value),
                1 => ("bootstrap_steps", 518, 0),
                // 0 (none) to 3 (action 2) are the default 3 actions' previous actions.
                _ => ("prev_action", 519, value.max(4)),
            };
            let (kind, mut bytes, record) = if sampled_kind {
                let items = batch
                    .transitions
                    .into_iter()
                    .map(|transition| SampledTransition { key: 1, probability: 0.5, weight: 1.0, transition })
                    .collect();
                let bytes = encode(1, 2, &SampleBatch { request_id: 5, items }.into());
                (Kind::SampleBatch, bytes, HEADER_BYTES + 12 + index * SAMPLED_TRANSITION_BYTES + 20)
            } else {
                (Kind::Transitions, encode_transitions(1, 2, &batch.transitions), HEADER_BYTES + 4 + index * TRANSITION_BYTES)
            };
            bytes[record + offset] = value;
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), kind).unwrap_err(),
                WireError::BadFlag { field, value, index }
            );
        }

        #[test]
        fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
            let _ = decode(&bytes, &Limits::default());
            for kind in Kind::ALL {
                let _ = decode_both(&bytes, &Limits::default(), kind);
            }
        }

        /// Random payloads behind a valid header reach the payload decoders.
        #[test]
        fn random_payloads_never_panic(
            kind in 0u8..=6,
            count in prop_oneof![0u32..8, any::<u32>()],
            rest in prop::collection::vec(any::<u8>(), 0..2048),
        ) {
            let mut payload = count.to_le_bytes().to_vec();
            payload.extend_from_slice(&rest);
            let bytes = frame(kind, &payload, u32::try_from(payload.len()).unwrap());
            let limits = Limits { num_actions: u8::MAX, max_items: usize::MAX, max_bytes: usize::MAX };
            if let Ok((header, msg)) = decode(&bytes, &limits) {
                prop_assert_eq!(encode(header.sender, header.sequence, &msg), bytes);
            }
        }

        /// Valid messages with a few bytes changed: never a panic, and whatever still decodes
        /// re-encodes to the very same bytes (the encoding is canonical).
        #[test]
        fn mutated_messages_never_panic(
            msg in message(),
            flips in prop::collection::vec((any::<prop::sample::Index>(), 1u8..=u8::MAX), 1..4),
        ) {
            let mut bytes = encode(1, 2, &msg);
            for (at, xor) in &flips {
                let i = at.index(bytes.len());
                bytes[i] ^= xor;
            }
            if let Ok((header, decoded)) = decode(&bytes, &Limits::default()) {
                prop_assert_eq!(encode(header.sender, header.sequence, &decoded), bytes);
            }
        }
    }

    #[test]
    fn sizes_match_the_layout() {
        assert_eq!(HEADER_BYTES, 24);
        assert_eq!(TRANSITION_BYTES, 544);
        assert_eq!(SAMPLED_TRANSITION_BYTES, 564);
        assert_eq!(PRIORITY_BYTES, 12);
        assert_eq!(SAMPLE_REQUEST_BYTES, 12);
        assert_eq!(WEIGHTS_FIXED_BYTES, 24);
    }

    /// Golden bytes: the layout cannot drift without this test failing.
    #[test]
    fn transition_layout_is_as_documented() {
        let mut t = Transition::zeroed();
        t.state[0] = 1.0;
        t.state[63] = 2.0;
        t.next_state[0] = 3.0;
        t.reward = -0.5;
        t.action = 2;
        t.prev_action = Some(1);
        t.done = true;
        t.bootstrap_steps = 3;
        t.actor = 0x0102_0304;
        t.step = 0x0506_0708;
        t.episode = 0x1112_1314_1516_1718;
        t.policy_version = 0x2122_2324_2526_2728;
        let bytes = encode_transitions(0xAABB_CCDD, 0x0011_2233_4455_6677, &[t.clone()]);
        assert_eq!(bytes.len(), HEADER_BYTES + 4 + TRANSITION_BYTES);
        assert_eq!(&bytes[0..4], b"LDRV");
        assert_eq!(&bytes[4..6], &[2, 0]);
        assert_eq!(bytes[6], 1);
        assert_eq!(bytes[7], 0);
        assert_eq!(&bytes[8..12], &[0xDD, 0xCC, 0xBB, 0xAA]);
        assert_eq!(
            &bytes[12..20],
            &[0x77, 0x66, 0x55, 0x44, 0x33, 0x22, 0x11, 0x00]
        );
        assert_eq!(&bytes[20..24], &(4 + 544u32).to_le_bytes());
        assert_eq!(&bytes[24..28], &1u32.to_le_bytes());
        let r = &bytes[28..];
        assert_eq!(&r[0..4], &1.0f32.to_le_bytes());
        assert_eq!(&r[252..256], &2.0f32.to_le_bytes());
        assert_eq!(&r[256..260], &3.0f32.to_le_bytes());
        assert_eq!(&r[512..516], &(-0.5f32).to_le_bytes());
        assert_eq!(&r[516..520], &[2, 1, 3, 2]);
        assert_eq!(&r[520..524], &[0x04, 0x03, 0x02, 0x01]);
        assert_eq!(&r[524..528], &[0x08, 0x07, 0x06, 0x05]);
        assert_eq!(&r[528..536], &0x1112_1314_1516_1718u64.to_le_bytes());
        assert_eq!(&r[536..544], &0x2122_2324_2526_2728u64.to_le_bytes());
        // The record alone, as the replay service's files hold it: the same bytes.
        let mut record = Vec::new();
        put_transition(&mut record, &t);
        assert_eq!(record.as_slice(), r);
        assert_eq!(read_transition_record(r, 3).unwrap(), t);
        assert!(matches!(
            read_transition_record(r, 2),
            Err(WireError::ActionOutOfRange { .. })
        ));
        assert!(matches!(
            read_transition_record(&r[..543], 3),
            Err(WireError::LengthMismatch { .. })
        ));
    }

    /// Byte 519: 0 is no previous action (as version 1's reserved byte, so the replay
    /// service's older files read), `k + 1` is action `k`, and it must name an action.
    #[test]
    fn the_previous_action_byte_names_an_action_or_none() {
        let mut t = Transition::zeroed();
        let mut record = Vec::new();
        put_transition(&mut record, &t);
        assert_eq!(record[519], 0);
        assert_eq!(
            read_transition_record(&record, 3).unwrap().prev_action,
            None
        );
        t.prev_action = Some(2);
        record.clear();
        put_transition(&mut record, &t);
        assert_eq!(record[519], 3);
        assert_eq!(read_transition_record(&record, 3).unwrap(), t);
        assert_eq!(
            read_transition_record(&record, 2).unwrap_err(),
            WireError::BadFlag {
                field: "prev_action",
                value: 3,
                index: 0
            }
        );
    }

    #[test]
    fn other_layouts_are_as_documented() {
        let w = encode(
            0,
            0,
            &WeightsMsg {
                version: 7,
                updates: 8,
                num_actions: 3,
                safetensors: vec![9, 10],
            }
            .into(),
        );
        assert_eq!(&w[20..24], &26u32.to_le_bytes());
        assert_eq!(
            &w[24..],
            &[
                7, 0, 0, 0, 0, 0, 0, 0, 8, 0, 0, 0, 0, 0, 0, 0, 3, 0, 0, 0, 2, 0, 0, 0, 9, 10
            ]
        );
        let q = encode(
            0,
            0,
            &SampleRequest {
                request_id: 0x0102,
                batch_size: 256,
            }
            .into(),
        );
        assert_eq!(&q[24..], &[2, 1, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0]);
        let p = encode(
            0,
            0,
            &PriorityUpdate {
                updates: vec![(5, 1.5)],
            }
            .into(),
        );
        assert_eq!(&p[24..28], &1u32.to_le_bytes());
        assert_eq!(&p[28..36], &5u64.to_le_bytes());
        assert_eq!(&p[36..40], &1.5f32.to_le_bytes());
        let item = SampledTransition {
            key: 11,
            probability: 0.25,
            weight: 0.5,
            transition: Transition::zeroed(),
        };
        let s = encode(
            0,
            0,
            &SampleBatch {
                request_id: 12,
                items: vec![item],
            }
            .into(),
        );
        assert_eq!(s.len(), HEADER_BYTES + 12 + SAMPLED_TRANSITION_BYTES);
        assert_eq!(&s[24..32], &12u64.to_le_bytes());
        assert_eq!(&s[32..36], &1u32.to_le_bytes());
        assert_eq!(&s[36..44], &11u64.to_le_bytes());
        assert_eq!(&s[44..52], &0.25f64.to_le_bytes());
        assert_eq!(&s[52..56], &0.5f32.to_le_bytes());
        assert_eq!(s[56 + 518], 1, "bootstrap_steps of the record");
    }

    #[test]
    fn empty_batches_round_trip() {
        let limits = Limits::default();
        for msg in [
            Message::from(TransitionBatch::default()),
            Message::from(WeightsMsg::default()),
            Message::from(SampleRequest::default()),
            Message::from(SampleBatch::default()),
            Message::from(PriorityUpdate::default()),
        ] {
            let bytes = encode(1, 2, &msg);
            let (_, decoded) = decode_both(&bytes, &limits, msg.kind()).unwrap();
            assert_eq!(decoded, msg);
        }
        assert_eq!(encode_transitions(1, 2, &[]).len(), HEADER_BYTES + 4);
    }

    #[test]
    fn typed_helpers_reject_other_kinds() {
        let limits = Limits::default();
        let messages = [
            Message::from(TransitionBatch {
                transitions: vec![Transition::zeroed()],
            }),
            Message::from(WeightsMsg::default()),
            Message::from(SampleRequest::default()),
            Message::from(SampleBatch::default()),
            Message::from(PriorityUpdate::default()),
        ];
        for msg in &messages {
            let bytes = encode(1, 2, msg);
            let found = msg.kind();
            let results = [
                (Kind::Transitions, decode_transitions(&bytes, &limits).err()),
                (Kind::Weights, decode_weights(&bytes, &limits).err()),
                (
                    Kind::SampleRequest,
                    decode_sample_request(&bytes, &limits).err(),
                ),
                (
                    Kind::SampleBatch,
                    decode_sample_batch(&bytes, &limits).err(),
                ),
                (Kind::Priorities, decode_priorities(&bytes, &limits).err()),
            ];
            for (expected, err) in results {
                if expected == found {
                    assert_eq!(err, None);
                } else {
                    assert_eq!(err, Some(WireError::WrongKind { expected, found }));
                }
            }
        }
    }

    #[test]
    fn too_many_items_are_rejected() {
        let limits = Limits {
            max_items: 2,
            ..Limits::default()
        };
        let t = Transition::zeroed();
        let item = SampledTransition {
            key: 0,
            probability: 1.0,
            weight: 1.0,
            transition: t.clone(),
        };
        let three = [
            Message::from(TransitionBatch {
                transitions: vec![t; 3],
            }),
            Message::from(SampleBatch {
                request_id: 0,
                items: vec![item; 3],
            }),
            Message::from(PriorityUpdate {
                updates: vec![(0, 1.0); 3],
            }),
            Message::from(SampleRequest {
                request_id: 0,
                batch_size: 3,
            }),
        ];
        for msg in &three {
            assert_eq!(
                decode(&encode(1, 2, msg), &limits).unwrap_err(),
                WireError::TooManyItems { count: 3, max: 2 },
                "{:?}",
                msg.kind()
            );
        }
        let two = Message::from(PriorityUpdate {
            updates: vec![(0, 1.0); 2],
        });
        assert!(decode(&encode(1, 2, &two), &limits).is_ok());
    }

    /// A count of u32::MAX with no items behind it must fail on the length check, not try to
    /// allocate 2 TiB.
    #[test]
    fn huge_counts_are_rejected_before_allocating() {
        let limits = Limits {
            num_actions: 3,
            max_items: usize::MAX,
            max_bytes: usize::MAX,
        };
        let count = u32::MAX.to_le_bytes();
        let huge = [
            (Kind::Transitions, count.to_vec()),
            (Kind::Priorities, count.to_vec()),
            (Kind::SampleBatch, [&[0u8; 8][..], &count].concat()),
        ];
        for (kind, payload) in huge {
            let err = decode(&reframe(kind, &payload), &limits).unwrap_err();
            assert!(
                matches!(err, WireError::Truncated { .. }),
                "{kind}: {err:?}"
            );
        }
        let mut weights = vec![0u8; 20];
        weights.extend_from_slice(&u32::MAX.to_le_bytes());
        let err = decode(&reframe(Kind::Weights, &weights), &limits).unwrap_err();
        assert_eq!(
            err,
            WireError::Truncated {
                needed: 24 + u32::MAX as usize,
                available: 24
            }
        );
        // A header declaring a huge payload that is not there.
        let err = decode(&frame(1, &[], u32::MAX), &limits).unwrap_err();
        assert_eq!(
            err,
            WireError::LengthMismatch {
                declared: u32::MAX as usize,
                actual: 0
            }
        );
    }

    #[test]
    fn action_equal_to_num_actions_is_rejected() {
        let mut t = Transition::zeroed();
        t.action = 3;
        let bytes = encode_transitions(0, 0, &[Transition::zeroed(), t.clone()]);
        assert_eq!(
            decode_transitions(&bytes, &Limits::default()).unwrap_err(),
            WireError::ActionOutOfRange {
                action: 3,
                num_actions: 3,
                index: 1
            }
        );
        t.action = 2;
        let bytes = encode_transitions(0, 0, &[t]);
        assert!(decode_transitions(&bytes, &Limits::default()).is_ok());
    }

    #[test]
    fn weights_reserved_bytes_must_be_zero() {
        let bytes = encode(
            0,
            0,
            &WeightsMsg {
                version: 1,
                updates: 2,
                num_actions: 3,
                safetensors: vec![1],
            }
            .into(),
        );
        for at in 17..20 {
            let mut bad = bytes.clone();
            bad[HEADER_BYTES + at] = 4;
            assert_eq!(
                decode_weights(&bad, &Limits::default()).unwrap_err(),
                WireError::BadFlag {
                    field: "weights.reserved",
                    value: 4,
                    index: 0
                }
            );
        }
    }

    #[test]
    fn errors_have_readable_messages() {
        let err = WireError::ActionOutOfRange {
            action: 7,
            num_actions: 3,
            index: 2,
        };
        assert_eq!(
            err.to_string(),
            "action 7 out of range for 3 actions in item 2"
        );
        let err = WireError::WrongKind {
            expected: Kind::Weights,
            found: Kind::SampleBatch,
        };
        assert_eq!(
            err.to_string(),
            "expected a weights message, got sample_batch"
        );
        assert_eq!(err.reason(), "wrong_kind");
        let err = WireError::BadMagic { found: *b"HTTP" };
        assert!(err.to_string().contains("48"), "{err}");
    }

    #[test]
    fn wire_stats_count_by_reason() {
        let limits = Limits::default();
        let good = encode(
            1,
            1,
            &SampleRequest {
                request_id: 1,
                batch_size: 32,
            }
            .into(),
        );
        let mut stats = WireStats::default();
        stats.record(&decode(&good, &limits));
        stats.record(&decode(&good, &limits));
        stats.record(&decode(&good[..10], &limits));
        stats.record(&decode_transitions(&good, &limits));
        stats.reject(&WireError::TooShort { len: 0 });
        assert_eq!(stats.accepted, 2);
        assert_eq!(stats.rejected, 3);
        assert_eq!(stats.rejected_by_reason.get("too_short"), Some(&2));
        assert_eq!(stats.rejected_by_reason.get("wrong_kind"), Some(&1));
        let json = serde_json::to_value(&stats).unwrap();
        assert_eq!(
            json,
            serde_json::json!({
                "accepted": 2,
                "rejected": 3,
                "rejected_by_reason": { "too_short": 2, "wrong_kind": 1 }
            })
        );
        let back: WireStats = serde_json::from_value(json).unwrap();
        assert_eq!(back, stats);
    }
}
