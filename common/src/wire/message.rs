//! The messages, one type per kind, and the bounds a decoder enforces.

use super::header::Kind;
use crate::transition::{SampledTransition, Transition};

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

/// What the replay service holds of one actor's batches: sequence numbers as the actor wrote
/// them (incarnation and counter, `crate::sequence`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Ack {
    pub actor: u32,
    /// The last batch received in order (held back or in the table).
    pub received: u64,
    /// The last batch that survives a crash of the replay service (in its log, or in the table
    /// when it keeps none).
    pub durable: u64,
}

/// The replay service's acknowledgements, to every actor at once.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AckBatch {
    /// Changes when the replay service restarts: what was received but not durable is gone.
    pub incarnation: u64,
    /// The actors whose figures changed (or all of them, about once a second).
    pub acks: Vec<Ack>,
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
    /// Kind 6.
    Acks(AckBatch),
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
            Message::Acks(_) => Kind::Acks,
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

impl From<AckBatch> for Message {
    fn from(m: AckBatch) -> Message {
        Message::Acks(m)
    }
}

impl From<PriorityUpdate> for Message {
    fn from(m: PriorityUpdate) -> Message {
        Message::Priorities(m)
    }
}

/// One mebibyte.
const MIB: usize = 1 << 20;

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
