//! Whole messages: the header and the payload into one exactly-sized allocation.

use super::header::{FLAGS_OFFSET, HEADER_BYTES, Kind, MAGIC, TRANSITION_FLAGS, WIRE_VERSION};
use super::message::Message;
use super::payload::{transitions_payload_len, write_transitions};
use crate::transition::Transition;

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

/// Sets `flags` (of [`TRANSITION_FLAGS`](super::TRANSITION_FLAGS)) on an encoded transition
/// message, in place; other bytes are left alone, as is a message too short to have a header.
pub fn set_transition_flags(message: &mut [u8], flags: u8) {
    if message.len() >= HEADER_BYTES && message[6] == Kind::Transitions as u8 {
        message[FLAGS_OFFSET] |= flags & TRANSITION_FLAGS;
    }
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
