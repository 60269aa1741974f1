//! Weights files of the Q-network: exact round trips, and refusal (never a panic) of anything
//! that is not exactly the architecture.

use burn::prelude::*;
use latentdrive_common::Rng;
use latentdrive_policy::qnet::{NetShape, QNetError, QNetwork, QPolicy};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::collections::BTreeMap;

fn latents(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n * 64).map(|_| rng.range(-2.0, 2.0) as f32).collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

type Tensors = BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>;

/// The tensors of a weights file, edited by `edit`, written back as a safetensors file.
fn rewrite(bytes: &[u8], edit: impl FnOnce(&mut Tensors)) -> Vec<u8> {
    let file = SafeTensors::deserialize(bytes).expect("a valid file");
    let mut tensors: Tensors = file
        .tensors()
        .into_iter()
        .map(|(name, v)| (name, (v.dtype(), v.shape().to_vec(), v.data().to_vec())))
        .collect();
    edit(&mut tensors);
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(name, (dtype, shape, data))| {
            (
                name.clone(),
                TensorView::new(*dtype, shape.clone(), data).expect("consistent view"),
            )
        })
        .collect();
    safetensors::serialize(views, None).expect("serializes")
}

/// The paper's network with `num_actions` outputs.
fn paper(num_actions: usize) -> NetShape {
    NetShape::paper(num_actions).expect("a valid action count")
}

fn net_bytes(num_actions: usize) -> Vec<u8> {
    QNetwork::new(&paper(num_actions), &Device::default()).to_bytes()
}

#[test]
fn round_trip_gives_bit_identical_q_values() {
    for num_actions in [3, 5, 7, 9] {
        let net = QNetwork::new(&paper(num_actions), &Device::default());
        let original = QPolicy::new(&net);
        let bytes = net.to_bytes();
        let restored = QPolicy::from_bytes(&bytes, &paper(num_actions)).expect("loads");
        assert_eq!(restored.num_actions(), num_actions);
        let x = latents(17, num_actions as u64);
        let (a, b) = (original.q_values(&x, 17), restored.q_values(&x, 17));
        assert_eq!(a.len(), 17 * num_actions);
        assert_eq!(bits(&a), bits(&b));
        // The file of the restored network is the same file.
        let again = QNetwork::from_bytes(&bytes, &paper(num_actions), &Device::default()).unwrap();
        assert!(
            again.to_bytes() == bytes,
            "the same weights give other bytes"
        );
    }
}

#[test]
fn the_policys_forward_is_the_networks() {
    for num_actions in [3, 5, 9] {
        let device = Device::default();
        let net = QNetwork::new(&paper(num_actions), &device);
        let x = latents(16, 30 + num_actions as u64);
        let reference: Vec<f32> = net
            .forward(Tensor::<2>::from_data(
                TensorData::new(x.clone(), [16, 64]),
                &device,
            ))
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        let ours = QPolicy::new(&net).q_values(&x, 16);
        assert_eq!(ours.len(), reference.len());
        for (a, b) in ours.iter().zip(&reference) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
        // Into a buffer, twice: the same actions, and the buffer reused.
        let policy = QPolicy::new(&net);
        let mut out = Vec::new();
        policy.greedy_into(&x, 16, &mut out);
        let first = out.clone();
        policy.greedy_into(&x, 16, &mut out);
        assert_eq!(out, first);
        assert_eq!(out, policy.greedy(&x, 16));
    }
}

#[test]
fn policy_batch_one_matches_batch_n_and_greedy_is_the_argmax() {
    let policy = QPolicy::from_bytes(&net_bytes(5), &paper(5)).unwrap();
    let x = latents(9, 4);
    let all = policy.q_values(&x, 9);
    let greedy = policy.greedy(&x, 9);
    for i in 0..9 {
        let one = policy.q_values(&x[i * 64..(i + 1) * 64], 1);
        for (a, b) in one.iter().zip(&all[i * 5..(i + 1) * 5]) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
        let row = &all[i * 5..(i + 1) * 5];
        let best = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        assert_eq!(row[greedy[i]], best);
        assert!(row[..greedy[i]].iter().all(|&q| q < best));
    }
    assert!(policy.q_values(&[], 0).is_empty());
}

#[test]
fn truncated_random_and_empty_bytes_are_format_errors() {
    let bytes = net_bytes(3);
    let mut rng = Rng::new(9);
    let random: Vec<u8> = (0..bytes.len()).map(|_| rng.next_u64() as u8).collect();
    for bad in [
        &bytes[..bytes.len() / 2],
        &bytes[..bytes.len() - 1],
        &bytes[..7],
        &random[..],
        &[][..],
    ] {
        let err = QPolicy::from_bytes(bad, &paper(3)).unwrap_err();
        assert!(matches!(err, QNetError::Format(_)), "{err}");
    }
}

#[test]
fn a_five_action_network_is_not_a_three_action_one() {
    let err = QPolicy::from_bytes(&net_bytes(5), &paper(3)).unwrap_err();
    match err {
        QNetError::Shape {
            name,
            expected,
            found,
        } => {
            assert!(name.starts_with("layers.5."), "{name}");
            assert!(expected.last() == Some(&3) && found.last() == Some(&5));
        }
        other => panic!("expected a shape error, got {other}"),
    }
    assert!(QPolicy::from_bytes(&net_bytes(3), &paper(9)).is_err());
    assert!(matches!(
        NetShape::paper(0).unwrap_err(),
        QNetError::ActionCount(0)
    ));
}

#[test]
fn missing_extra_and_transposed_tensors_are_refused() {
    let bytes = net_bytes(3);
    let missing = rewrite(&bytes, |t| {
        t.remove("layers.2.bias");
    });
    match QPolicy::from_bytes(&missing, &paper(3)).unwrap_err() {
        QNetError::Tensors {
            missing,
            unexpected,
            ..
        } => {
            assert_eq!(missing, vec!["layers.2.bias".to_string()]);
            assert!(unexpected.is_empty());
        }
        other => panic!("{other}"),
    }
    let extra = rewrite(&bytes, |t| {
        t.insert(
            "layers.6.weight".into(),
            (Dtype::F32, vec![1], 0f32.to_le_bytes().to_vec()),
        );
    });
    match QPolicy::from_bytes(&extra, &paper(3)).unwrap_err() {
        QNetError::Tensors { unexpected, .. } => {
            assert_eq!(unexpected, vec!["layers.6.weight".to_string()])
        }
        other => panic!("{other}"),
    }
    // Same number of floats, PyTorch's [out, in] layout instead of burn's [in, out].
    let transposed = rewrite(&bytes, |t| {
        let w = t.get_mut("layers.0.weight").unwrap();
        w.1 = vec![100, 64];
    });
    assert!(matches!(
        QPolicy::from_bytes(&transposed, &paper(3)).unwrap_err(),
        QNetError::Shape { .. }
    ));
}

#[test]
fn non_finite_and_non_f32_weights_are_refused() {
    let bytes = net_bytes(3);
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let poisoned = rewrite(&bytes, |t| {
            let w = t.get_mut("layers.3.weight").unwrap();
            w.2[40..44].copy_from_slice(&bad.to_le_bytes());
        });
        match QPolicy::from_bytes(&poisoned, &paper(3)).unwrap_err() {
            QNetError::NonFinite { name } => assert_eq!(name, "layers.3.weight"),
            other => panic!("{other}"),
        }
    }
    let as_f64 = rewrite(&bytes, |t| {
        let b = t.get_mut("layers.5.bias").unwrap();
        b.0 = Dtype::F64;
        b.2 = vec![0u8; 3 * 8];
    });
    assert!(matches!(
        QPolicy::from_bytes(&as_f64, &paper(3)).unwrap_err(),
        QNetError::Dtype { .. }
    ));
    // The untouched file still loads: the edits above are what was refused.
    assert!(QPolicy::from_bytes(&rewrite(&bytes, |_| {}), &paper(3)).is_ok());
}
