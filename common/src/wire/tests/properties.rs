//! Property tests: every message round-trips and re-encodes to the same bytes, and every way of
//! damaging one is rejected for its reason, without a panic.

use super::*;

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
    fn wrong_version_is_rejected(msg in message(), version in any::<u16>().prop_filter("not ours", |v| !(OLDEST_WIRE_VERSION..=WIRE_VERSION).contains(v))) {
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
    fn header_flags_are_checked(msg in message(), value in 1u8..=u8::MAX) {
        let mut bytes = encode(1, 2, &msg);
        bytes[FLAGS_OFFSET] = value;
        let got = decode_both(&bytes, &Limits::default(), msg.kind());
        if msg.kind() == Kind::Transitions && value & !TRANSITION_FLAGS == 0 {
            // The transition flags: the message decodes, and carries them.
            let (header, decoded) = got.unwrap();
            prop_assert_eq!(header.flags, value);
            prop_assert_eq!(decoded, msg);
        } else {
            prop_assert_eq!(got.unwrap_err(), WireError::BadFlag { field: "header.flags", value, index: 0 });
        }
    }

    #[test]
    fn a_version_2_message_decodes_without_flags(msg in message(), value in 1u8..=u8::MAX) {
        let mut bytes = encode(1, 2, &msg);
        bytes[4..6].copy_from_slice(&OLDEST_WIRE_VERSION.to_le_bytes());
        let got = decode_both(&bytes, &Limits::default(), msg.kind());
        if msg.kind() == Kind::Acks {
            // Version 2 had no acknowledgements.
            prop_assert_eq!(got.unwrap_err(), WireError::UnsupportedVersion { found: 2, supported: WIRE_VERSION });
        } else {
            prop_assert_eq!(got.unwrap().1, msg.clone());
            bytes[FLAGS_OFFSET] = value;
            prop_assert_eq!(
                decode_both(&bytes, &Limits::default(), msg.kind()).unwrap_err(),
                WireError::BadFlag { field: "header.flags", value, index: 0 }
            );
        }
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
