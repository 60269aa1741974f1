//! The encoder–decoder's contracts: layer-by-layer shapes, it can learn, save → load is exact,
//! and the exported encoder gives the trained encoder's latents.

use burn::module::Module;
use burn::prelude::*;
use burn::store::ModuleSnapshot;
use latentdrive_common::config::{PerceptionConfig, TrackKind, Weather};
use latentdrive_perception::LatentEncoder;
use latentdrive_perception::dataset::{Frame, FrameInfo};
use latentdrive_perception::encoder::{device, rgb_to_tensor};
use latentdrive_perception::model::{Autoencoder, Encoder, LATENT, Preset};
use latentdrive_perception::store::{Manifest, Naming, load_weights, save_weights};
use latentdrive_perception::train::{Trainer, loss_weights};
use latentdrive_sim::{LABEL_BYTES, RGB_BYTES};

fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("ld-perc-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn shapes_layer_by_layer() {
    for preset in Preset::ALL {
        let w = preset.widths().0;
        let dev = device();
        let model = Autoencoder::empty(preset.widths(), &dev);
        let x = Tensor::<4>::zeros([2, 3, 128, 128], &dev);
        let enc: Vec<[usize; 4]> = model
            .encoder
            .stages(x.clone())
            .iter()
            .map(|t| t.dims())
            .collect();
        assert_eq!(
            enc,
            vec![
                [2, w[0], 64, 64],
                [2, w[1], 32, 32],
                [2, w[2], 16, 16],
                [2, w[3], 8, 8],
                [2, w[4], 4, 4],
                [2, LATENT, 1, 1],
            ],
            "{preset} encoder"
        );
        let z = model.encoder.forward(x);
        assert_eq!(z.dims(), [2, LATENT]);
        let dec: Vec<[usize; 4]> = model.decoder.stages(z).iter().map(|t| t.dims()).collect();
        assert_eq!(
            dec,
            vec![
                [2, w[4], 4, 4],
                [2, w[3], 8, 8],
                [2, w[2], 16, 16],
                [2, w[1], 32, 32],
                [2, w[0], 64, 64],
                [2, 13, 128, 128],
            ],
            "{preset} decoder"
        );
    }
}

/// Four fixed, distinct frames: horizontal bands of classes with matching colours.
fn frames() -> Vec<Frame> {
    (0..4u8)
        .map(|k| {
            let mut rgb = vec![0u8; RGB_BYTES];
            let mut labels = vec![0u8; LABEL_BYTES];
            for row in 0..128usize {
                for col in 0..128usize {
                    let class = if row > 64 + k as usize * 8 {
                        7
                    } else if col < 20 + k as usize * 10 {
                        1
                    } else if row > 60 {
                        8
                    } else {
                        0
                    };
                    labels[row * 128 + col] = class;
                    let c = latentdrive_common::Class::from_id(class).unwrap().color();
                    rgb[(row * 128 + col) * 3..(row * 128 + col) * 3 + 3].copy_from_slice(&c);
                }
            }
            Frame {
                info: FrameInfo {
                    track: TrackKind::Straight,
                    weather: Weather::Clear,
                    seed: k as u64,
                    episode: 0,
                    step: 0,
                },
                rgb,
                labels,
            }
        })
        .collect()
}

#[test]
fn training_on_four_frames_halves_the_loss() {
    let frames = frames();
    let refs: Vec<&Frame> = frames.iter().collect();
    let cfg = PerceptionConfig {
        preset: "tiny".into(),
        batch_size: 4,
        learning_rate: 2e-3,
        augment: false,
        ..PerceptionConfig::default()
    };
    let mut t = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    let first = t.step_on(&refs);
    let mut last = first;
    for _ in 0..150 {
        last = t.step_on(&refs);
        if last < first * 0.25 {
            break;
        }
    }
    assert!(last < first * 0.5, "loss {first} → {last}");
}

#[test]
fn save_then_load_gives_bit_identical_outputs() {
    let dir = temp_dir("saveload");
    let dev = device();
    let model = Autoencoder::seeded(Preset::Tiny.widths(), 3, &dev).valid();
    let f = frames();
    let mut rgb = f[0].rgb.clone();
    rgb.extend_from_slice(&f[1].rgb);
    let x = rgb_to_tensor(&rgb, 2, &dev);
    let before = model.logits(x.clone()).into_data();
    save_weights(&model, &dir.join("model.safetensors"), Naming::Burn).unwrap();
    let mut other = Autoencoder::seeded(Preset::Tiny.widths(), 99, &dev).valid();
    assert_ne!(
        other.logits(x.clone()).into_data(),
        before,
        "a fresh model differs"
    );
    load_weights(&mut other, &dir.join("model.safetensors"), Naming::Burn).unwrap();
    assert_eq!(other.logits(x).into_data(), before);

    // The exported encoder (PyTorch naming) gives the same latents as the model's encoder.
    save_weights(
        &model.encoder,
        &dir.join("encoder.safetensors"),
        Naming::PyTorch,
    )
    .unwrap();
    Manifest::new("tiny", Preset::Tiny.widths(), None, 0, 3)
        .save(&dir)
        .unwrap();
    let exported = LatentEncoder::load(&dir).unwrap();
    let direct = LatentEncoder::from_encoder(&model.encoder);
    assert_eq!(exported.encode(&rgb, 2), direct.encode(&rgb, 2));
    // Batch 1 and batch N agree (to float rounding: the inference path's matrix products
    // are tiled by batch size, which may change the last bit).
    let batched = exported.encode(&rgb, 2);
    let single = exported.encode(&f[1].rgb, 1);
    let gap = batched[LATENT..]
        .iter()
        .zip(&single)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(gap < 1e-6, "batch of one vs row of two: {gap:e}");

    // A wrong architecture is refused with the file's name.
    let mut wrong = Encoder::empty(Preset::Slim.widths(), &dev);
    let err = load_weights(
        &mut wrong,
        &dir.join("encoder.safetensors"),
        Naming::PyTorch,
    )
    .unwrap_err();
    assert!(err.to_string().contains("encoder.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn augmentation_changes_colours_deterministically() {
    use latentdrive_common::Rng;
    use latentdrive_perception::train::augment;
    let f = frames();
    let mut a = f[0].rgb.clone();
    let mut b = f[0].rgb.clone();
    augment(&mut a, &mut Rng::new(5));
    augment(&mut b, &mut Rng::new(5));
    assert_eq!(a, b, "same seed, same change");
    let mad: f64 = a
        .iter()
        .zip(&f[0].rgb)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .sum::<f64>()
        / a.len() as f64;
    assert!(mad > 2.0, "augmentation changed little: {mad}");
    let mut c = f[0].rgb.clone();
    augment(&mut c, &mut Rng::new(6));
    assert_ne!(a, c);
}

#[test]
fn fine_tuning_starts_from_the_given_models_weights() {
    let dir = temp_dir("init");
    let dev = device();
    let model = Autoencoder::seeded(Preset::Tiny.widths(), 5, &dev).valid();
    save_weights(&model, &dir.join("model.safetensors"), Naming::Burn).unwrap();
    Manifest::new("tiny", Preset::Tiny.widths(), None, 0, 5)
        .save(&dir)
        .unwrap();
    let f = frames();
    let refs: Vec<&Frame> = f.iter().collect();
    let x = rgb_to_tensor(&f[0].rgb, 1, &dev);
    let want = model.logits(x.clone()).into_data();

    let cfg = PerceptionConfig {
        preset: "tiny".into(),
        seed: 11,
        ..PerceptionConfig::default()
    };
    let mut t = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    assert_ne!(
        t.inference_model().logits(x.clone()).into_data(),
        want,
        "a fresh trainer starts elsewhere"
    );
    t.init_from(&dir).unwrap();
    assert_eq!(t.inference_model().logits(x).into_data(), want);
    assert_eq!(t.step, 0);

    // Another preset's configuration is refused, naming the folder.
    let slim = PerceptionConfig {
        preset: "slim".into(),
        ..cfg
    };
    let mut t = Trainer::new(&slim, loss_weights(None, &refs)).unwrap();
    let err = t.init_from(&dir).unwrap_err().to_string();
    assert!(
        err.contains("`tiny` model") && err.contains("slim"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `perception.decoder_only`: a decoder trained for an encoder folder that has none (as
/// `models/encoder-augmented` had none) learns, and leaves the encoder, weights and BatchNorm
/// statistics, bit for bit as the actors load it.
#[test]
fn a_decoder_trained_alone_learns_and_leaves_the_encoder_bit_for_bit() {
    let dir = temp_dir("decoder-only");
    let dev = device();
    let model = Autoencoder::seeded(Preset::Tiny.widths(), 5, &dev).valid();
    save_weights(
        &model.encoder,
        &dir.join("encoder.safetensors"),
        Naming::PyTorch,
    )
    .unwrap();
    Manifest::new("tiny", Preset::Tiny.widths(), None, 0, 5)
        .save(&dir)
        .unwrap();
    assert!(!dir.join("model.safetensors").exists(), "no decoder");
    let f = frames();
    let refs: Vec<&Frame> = f.iter().collect();
    let cfg = PerceptionConfig {
        preset: "tiny".into(),
        batch_size: 4,
        learning_rate: 2e-3,
        augment: false,
        decoder_only: true,
        ..PerceptionConfig::default()
    };
    let mut t = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    t.init_from(&dir).unwrap();
    let first = t.step_on(&refs);
    let mut last = first;
    for _ in 0..300 {
        last = t.step_on(&refs);
        if last < first * 0.25 {
            break;
        }
    }
    assert!(last < first * 0.5, "loss {first} → {last}");

    let trained = t.inference_model();
    let (before, after) = (tensors(&model.encoder), tensors(&trained.encoder));
    assert!(before.len() > 10, "{} tensors", before.len());
    assert!(before == after, "the encoder changed");
    let mut rgb = f[0].rgb.clone();
    rgb.extend_from_slice(&f[3].rgb);
    assert_eq!(
        LatentEncoder::from_encoder(&trained.encoder).encode(&rgb, 2),
        LatentEncoder::load(&dir).unwrap().encode(&rgb, 2),
        "the latents the actors compute"
    );
    // The decoder did change.
    let x = rgb_to_tensor(&rgb, 2, &dev);
    assert_ne!(
        trained.logits(x.clone()).into_data(),
        model.logits(x).into_data()
    );
    // Its checkpoint is not resumed as a whole-model training, nor the other way round.
    let ck = temp_dir("decoder-only-ck");
    t.save_checkpoint(&ck).unwrap();
    let whole = PerceptionConfig {
        decoder_only: false,
        ..cfg.clone()
    };
    let mut other = Trainer::new(&whole, loss_weights(None, &refs)).unwrap();
    let err = other.load_checkpoint(&ck).unwrap_err().to_string();
    assert!(err.contains("decoder_only = true"), "{err}");
    let mut again = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    assert!(again.load_checkpoint(&ck).unwrap());
    assert!(
        tensors(again.model()) == tensors(t.model()),
        "resumed as saved"
    );
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&ck).unwrap();
}

/// Every tensor of a model or module (weights and BatchNorm statistics), by name, as bytes.
fn tensors<M: ModuleSnapshot>(model: &M) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = ModuleSnapshot::collect(model, None, None, false)
        .into_iter()
        .map(|t| (t.name.clone(), t.to_bytes().expect("tensor bytes").to_vec()))
        .collect();
    out.sort();
    out
}

/// Training k steps, checkpointing, and going on in a new trainer gives the uninterrupted run's
/// weights to the bit (weights, BatchNorm statistics, Adam's moments, the batch and
/// augmentation streams).
#[test]
fn resumed_training_is_bit_identical_to_uninterrupted() {
    let f = frames();
    let refs: Vec<&Frame> = f.iter().collect();
    let cfg = PerceptionConfig {
        preset: "tiny".into(),
        batch_size: 2,
        seed: 3,
        augment: true,
        ..PerceptionConfig::default()
    };
    let run = |t: &mut Trainer, steps: u64| {
        for _ in 0..steps {
            let batch = t.batch(&refs, t.step);
            t.step_on(&batch);
        }
    };
    let mut whole = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    run(&mut whole, 4);

    let dir = temp_dir("resume");
    let mut first = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    run(&mut first, 2);
    first.save_checkpoint(&dir).unwrap();
    let mut second = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    assert!(
        second.load_checkpoint(&dir).unwrap(),
        "a complete checkpoint"
    );
    assert_eq!(second.step, 2);
    run(&mut second, 2);

    let (a, b) = (tensors(whole.model()), tensors(second.model()));
    assert_eq!(a.len(), b.len());
    assert!(a.len() > 20, "{} tensors", a.len());
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert!(x == y, "{name} differs after resuming");
    }
    // Adam's moments too: one more step from each stays identical.
    run(&mut whole, 1);
    run(&mut second, 1);
    assert!(
        tensors(whole.model()) == tensors(second.model()),
        "the step after"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// burn initializes lazily from one process-wide generator: two trainers of one seed start
/// from and step to the same weights while another thread builds and trains beside them.
#[test]
fn a_trainer_is_a_function_of_its_seed_while_others_train() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let f = frames();
    let refs: Vec<&Frame> = f.iter().collect();
    let cfg = PerceptionConfig {
        preset: "tiny".into(),
        batch_size: 2,
        seed: 3,
        ..PerceptionConfig::default()
    };
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let busy = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let f = frames();
            let refs: Vec<&Frame> = f.iter().collect();
            let mut seed = 100;
            while !stop.load(Ordering::Relaxed) {
                let cfg = PerceptionConfig {
                    preset: "tiny".into(),
                    batch_size: 2,
                    seed,
                    ..PerceptionConfig::default()
                };
                let mut t = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
                t.step_on(&refs);
                seed += 1;
            }
        })
    };
    let mut a = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    let mut b = Trainer::new(&cfg, loss_weights(None, &refs)).unwrap();
    let same_start = tensors(a.model()) == tensors(b.model());
    let mut same_steps = true;
    for _ in 0..2 {
        let (ba, bb) = (a.batch(&refs, a.step), b.batch(&refs, b.step));
        same_steps &= a.step_on(&ba) == b.step_on(&bb);
        same_steps &= tensors(a.model()) == tensors(b.model());
    }
    stop.store(true, Ordering::Relaxed);
    busy.join().unwrap();
    assert!(same_start, "the same initial weights");
    assert!(same_steps, "the same losses and weights after each step");
}

#[test]
fn a_label_autoencoder_reads_the_labels_in_class_colours_and_never_the_camera() {
    use latentdrive_common::config::PerceptionInput;
    // These frames' camera images are their label images in the class colours, so a label
    // autoencoder (whose photometric augmentation must stay off) and an unaugmented camera
    // model see the same bytes: the same losses, bit for bit.
    let frames = frames();
    let losses = |cfg: &PerceptionConfig, frames: &[Frame]| {
        let refs: Vec<&Frame> = frames.iter().collect();
        let mut t = Trainer::new(cfg, loss_weights(None, &refs)).unwrap();
        (0..3).map(|_| t.step_on(&refs)).collect::<Vec<f32>>()
    };
    let base = PerceptionConfig {
        preset: "tiny".into(),
        batch_size: 4,
        ..PerceptionConfig::default()
    };
    let labels = PerceptionConfig {
        input: PerceptionInput::Labels,
        augment: true,
        ..base.clone()
    };
    let camera = PerceptionConfig {
        input: PerceptionInput::Rgb,
        augment: false,
        ..base
    };
    let of_labels = losses(&labels, &frames);
    assert_eq!(of_labels, losses(&camera, &frames));
    // Another camera image, the same labels: the label autoencoder does not notice, a camera
    // model does.
    let mut scrambled = frames.clone();
    for f in &mut scrambled {
        for (i, b) in f.rgb.iter_mut().enumerate() {
            *b = (i * 31 % 251) as u8;
        }
    }
    assert_eq!(of_labels, losses(&labels, &scrambled));
    assert_ne!(of_labels, losses(&camera, &scrambled));
}
