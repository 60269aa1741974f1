//! Golden bytes of every layout, and the decoder's rejections by example.

use super::*;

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
    assert_eq!(&bytes[4..6], &[3, 0]);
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
    let a = encode(
        0,
        3,
        &AckBatch {
            incarnation: 0x0102,
            acks: vec![Ack {
                actor: 7,
                received: 0x0A0B,
                durable: 0x0A09,
            }],
        }
        .into(),
    );
    assert_eq!(a[6], 6);
    assert_eq!(ACK_BYTES, 20);
    assert_eq!(&a[20..24], &32u32.to_le_bytes());
    assert_eq!(
        &a[24..],
        &[
            2, 1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 7, 0, 0, 0, 0x0B, 0x0A, 0, 0, 0, 0, 0, 0, 0x09,
            0x0A, 0, 0, 0, 0, 0, 0
        ]
    );
}

/// Header byte 7: the flags of an acknowledged sender, set in place on an encoded batch.
#[test]
fn transition_flags_are_byte_7_and_only_transitions_carry_them() {
    let mut t = encode_transitions(1, 2, &[Transition::zeroed()]);
    set_transition_flags(&mut t, FLAG_ACKED);
    assert_eq!(t[7], 1);
    set_transition_flags(&mut t, FLAG_RESYNC);
    assert_eq!(t[7], 3);
    let (h, _) = decode_transitions(&t, &Limits::default()).unwrap();
    assert_eq!(h.flags, FLAG_ACKED | FLAG_RESYNC);
    // Nothing but the transition flags, and only on transitions.
    set_transition_flags(&mut t, 0xF0);
    assert_eq!(t[7], 3);
    let mut p = encode(1, 2, &PriorityUpdate::default().into());
    set_transition_flags(&mut p, FLAG_ACKED);
    assert_eq!(p[7], 0);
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
