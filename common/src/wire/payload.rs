//! Each kind's payload: its size, how it is written and how it is read and checked.

use super::bytes::{Reader, put_count, widen};
use super::error::WireError;
use super::header::{
    ACK_BYTES, HEADER_BYTES, Kind, PRIORITY_BYTES, SAMPLE_REQUEST_BYTES, SAMPLED_TRANSITION_BYTES,
    TRANSITION_BYTES, WEIGHTS_FIXED_BYTES,
};
use super::message::{
    Ack, AckBatch, Limits, Message, PriorityUpdate, SampleBatch, SampleRequest, TransitionBatch,
    WeightsMsg,
};
use super::record::{read_transition, write_transition};
use crate::transition::{SampledTransition, Transition};

/// A kind's payload: written after the header, read from the bytes after it.
pub(super) trait Payload {
    const KIND: Kind;
    fn write_payload(&self, out: &mut Vec<u8>);
    fn read_payload(r: &mut Reader<'_>, limits: &Limits) -> Result<Self, WireError>
    where
        Self: Sized;
}

/// The payloads of `Message`s, whole.
impl Message {
    /// Size of the payload in bytes.
    pub fn payload_len(&self) -> usize {
        match self {
            Message::Transitions(m) => m.payload_len(),
            Message::Weights(m) => m.payload_len(),
            Message::SampleRequest(m) => m.payload_len(),
            Message::SampleBatch(m) => m.payload_len(),
            Message::Priorities(m) => m.payload_len(),
            Message::Acks(m) => m.payload_len(),
        }
    }

    /// Size of the whole encoded message (header and payload).
    pub fn encoded_len(&self) -> usize {
        HEADER_BYTES + self.payload_len()
    }

    pub(super) fn write_payload(&self, out: &mut Vec<u8>) {
        match self {
            Message::Transitions(m) => m.write_payload(out),
            Message::Weights(m) => m.write_payload(out),
            Message::SampleRequest(m) => m.write_payload(out),
            Message::SampleBatch(m) => m.write_payload(out),
            Message::Priorities(m) => m.write_payload(out),
            Message::Acks(m) => m.write_payload(out),
        }
    }
}

pub(super) fn transitions_payload_len(count: usize) -> usize {
    4 + count * TRANSITION_BYTES
}

pub(super) fn write_transitions(transitions: &[Transition], out: &mut Vec<u8>) {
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

impl AckBatch {
    /// Size of the encoded payload.
    pub fn payload_len(&self) -> usize {
        8 + 4 + self.acks.len() * ACK_BYTES
    }
}

impl Payload for AckBatch {
    const KIND: Kind = Kind::Acks;

    fn write_payload(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.incarnation.to_le_bytes());
        put_count(out, self.acks.len());
        for a in &self.acks {
            out.extend_from_slice(&a.actor.to_le_bytes());
            out.extend_from_slice(&a.received.to_le_bytes());
            out.extend_from_slice(&a.durable.to_le_bytes());
        }
    }

    fn read_payload(r: &mut Reader<'_>, limits: &Limits) -> Result<Self, WireError> {
        r.need(8)?;
        let incarnation = r.u64()?;
        let count = r.count(limits, ACK_BYTES)?;
        let mut acks = Vec::with_capacity(count);
        for _ in 0..count {
            acks.push(Ack {
                actor: r.u32()?,
                received: r.u64()?,
                durable: r.u64()?,
            });
        }
        Ok(AckBatch { incarnation, acks })
    }
}
