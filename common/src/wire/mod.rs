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
//! | 7      | 1    | flags       | transitions: [`FLAG_ACKED`] \| [`FLAG_RESYNC`]; others 0 |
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
//! | 6 `Acks`          | incarnation u64, count u32, `count` × (actor u32, received u64, durable u64) |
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
//! Version 2 messages (no flags, no kind 6) still decode: [`OLDEST_WIRE_VERSION`].
//!
//! Decoding checks, in order: the header (length, magic, version, kind, flags), the
//! total size against [`Limits::max_bytes`], the declared payload length against the bytes
//! present, then the payload: item counts against [`Limits::max_items`] and against the bytes
//! present (before anything is allocated), flags, action range and finiteness of every float.
//! Decoding never panics.
//!
//! Where each part is: the constants, the kind byte and the header in `header`; the messages
//! and the decoder's [`Limits`] in `message`; [`WireError`] and [`WireStats`] in `error`; the
//! bounds-checked reader and the writers' primitives in `bytes`; the transition record in
//! `record`; each kind's payload (its size, how it is written and read) in `payload`; whole
//! messages in `encode` and `decode`; golden bytes (`tests/golden.rs`) and property tests
//! (`tests/properties.rs`) under `tests/`.

mod bytes;
mod decode;
mod encode;
mod error;
mod header;
mod message;
mod payload;
mod record;

pub use decode::{
    decode, decode_acks, decode_header, decode_priorities, decode_sample_batch,
    decode_sample_request, decode_transitions, decode_weights,
};
pub use encode::{encode, encode_transitions, encode_transitions_into, set_transition_flags};
pub use error::{WireError, WireStats};
pub use header::{
    ACK_BYTES, FLAG_ACKED, FLAG_RESYNC, FLAGS_OFFSET, HEADER_BYTES, Header, Kind, MAGIC,
    OLDEST_WIRE_VERSION, PRIORITY_BYTES, SAMPLE_REQUEST_BYTES, SAMPLED_TRANSITION_BYTES,
    TRANSITION_BYTES, TRANSITION_FLAGS, WEIGHTS_FIXED_BYTES, WIRE_VERSION,
};
pub use message::{
    Ack, AckBatch, Limits, Message, PriorityUpdate, SampleBatch, SampleRequest, TransitionBatch,
    WeightsMsg,
};
pub use record::{put_transition, read_transition_record};

#[cfg(test)]
mod tests;
