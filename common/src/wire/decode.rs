//! Whole messages: the header checked, then the payload of its kind.

use super::bytes::{Reader, flag, widen};
use super::error::WireError;
use super::header::{
    FLAGS_OFFSET, HEADER_BYTES, Header, Kind, MAGIC, OLDEST_WIRE_VERSION, TRANSITION_FLAGS,
    WIRE_VERSION,
};
use super::message::{
    AckBatch, Limits, Message, PriorityUpdate, SampleBatch, SampleRequest, TransitionBatch,
    WeightsMsg,
};
use super::payload::Payload;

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
    if !(OLDEST_WIRE_VERSION..=WIRE_VERSION).contains(&version) {
        return Err(WireError::UnsupportedVersion {
            found: version,
            supported: WIRE_VERSION,
        });
    }
    let kind = Kind::try_from(head[6])?;
    let flags = head[FLAGS_OFFSET];
    // Version 2 had neither flags nor acknowledgements.
    let allowed = match (version, kind) {
        (WIRE_VERSION, Kind::Transitions) => TRANSITION_FLAGS,
        _ => 0,
    };
    if version < WIRE_VERSION && kind == Kind::Acks {
        return Err(WireError::UnsupportedVersion {
            found: version,
            supported: WIRE_VERSION,
        });
    }
    if flags & !allowed != 0 {
        return Err(flag("header.flags", flags, 0));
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
            flags,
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
        Kind::Acks => Message::Acks(read_all(payload, limits)?),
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

/// Decodes a [`Kind::Acks`] message; any other kind is `WrongKind`.
pub fn decode_acks(bytes: &[u8], limits: &Limits) -> Result<(Header, AckBatch), WireError> {
    decode_typed(bytes, limits)
}
