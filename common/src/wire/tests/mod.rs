//! The wire format's tests: the strategies and helpers they share here, the golden bytes and
//! the decoder's cases by example in `golden`, the property tests in `properties`.

use super::*;
use crate::transition::{LATENT_DIM, SampledTransition, Transition};
use proptest::prelude::*;

mod golden;
mod properties;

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

fn ack_batch(max: usize) -> impl Strategy<Value = AckBatch> {
    (
        any::<u64>(),
        prop::collection::vec((any::<u32>(), any::<u64>(), any::<u64>()), 0..=max),
    )
        .prop_map(|(incarnation, acks)| AckBatch {
            incarnation,
            acks: acks
                .into_iter()
                .map(|(actor, received, durable)| Ack {
                    actor,
                    received,
                    durable,
                })
                .collect(),
        })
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
        ack_batch(3).prop_map(Message::from),
    ]
}

/// Decodes with `decode` and with the typed helper for the message's kind.
fn decode_both(bytes: &[u8], limits: &Limits, kind: Kind) -> Result<(Header, Message), WireError> {
    let typed = match kind {
        Kind::Transitions => decode_transitions(bytes, limits).map(|(h, m)| (h, m.into())),
        Kind::Weights => decode_weights(bytes, limits).map(|(h, m)| (h, m.into())),
        Kind::SampleRequest => decode_sample_request(bytes, limits).map(|(h, m)| (h, m.into())),
        Kind::SampleBatch => decode_sample_batch(bytes, limits).map(|(h, m)| (h, m.into())),
        Kind::Priorities => decode_priorities(bytes, limits).map(|(h, m)| (h, m.into())),
        Kind::Acks => decode_acks(bytes, limits).map(|(h, m)| (h, m.into())),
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
            sequence,
            flags: 0,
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
