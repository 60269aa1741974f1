//! Every shipped encoder keeps the segmentation quality it was measured at: CI records a small
//! test set (seed 2, never trained on: two episodes of every track kind in every weather),
//! evaluates every `models/encoder-*` folder on it with its decoder, and fails if its mean IoU
//! falls below the thresholds in its `regression.toml`. A freshly initialized model fails the
//! same check (tested below).

mod shipped;

use latentdrive_common::config::{CollectConfig, SimConfig, TrackKind, Weather};
use latentdrive_perception::LatentEncoder;
use latentdrive_perception::dataset::{Frame, read_dataset};
use latentdrive_perception::encoder::device;
use latentdrive_perception::eval::evaluate;
use latentdrive_perception::model::{Autoencoder, Preset};
use latentdrive_perception::store::Manifest;
use latentdrive_perception::train::load_model;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// `models/encoder-*/regression.toml`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Regression {
    /// CI fails below these, on the test set of [`test_set`].
    min_seen_miou: f64,
    min_held_out_miou: f64,
    measured: Measured,
}

/// What the model gave on the same test set when the thresholds were set.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Measured {
    seen_miou: f64,
    held_out_miou: f64,
    date: String,
}

/// How far below its measurement a threshold sits. The evaluation is deterministic on a
/// machine, and every recorded figure has come out the same to four decimals on each machine
/// CI has run on since (2026-12-22: all five exactly); this is room for a CPU whose SIMD paths
/// (the software rasterizer's, the convolutions') round differently, which moves a handful of
/// the 632 × 16 384 pixels. About 1.5 % of the lowest figure (0.2039): a model that loses a
/// tenth of one class's IoU everywhere (0.1 / 13 classes = 0.008) fails.
const MARGIN: f64 = 0.003;

fn shipped_encoders() -> Vec<PathBuf> {
    shipped::model_folders("encoder-")
}

fn regression(model: &Path) -> Regression {
    let path = model.join("regression.toml");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: every shipped encoder needs one ({e})", path.display()));
    toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Two episodes of every track kind in every weather, recorded with seed 2.
fn test_set() -> &'static [Frame] {
    static FRAMES: OnceLock<Vec<Frame>> = OnceLock::new();
    FRAMES.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("ld-shipped-encoders-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("test.mcap");
        let collect = CollectConfig {
            episodes: (2 * TrackKind::ORIGINAL.len() * Weather::ALL.len()) as u32,
            seed: 2,
            ..CollectConfig::default()
        };
        let gpu = latentdrive_sim::Gpu::new().expect("a graphics adapter");
        latentdrive_perception::collect::collect(
            &SimConfig::default(),
            &collect,
            &[Weather::Sunset, Weather::Night, Weather::HeavyRain],
            &path,
            gpu,
            |_| {},
        )
        .unwrap();
        let frames = read_dataset(&path).unwrap().frames;
        let _ = std::fs::remove_dir_all(&dir);
        frames
    })
}

/// Mean IoU (seen, held-out weather) of `model` reading what `manifest` says, with the
/// manifest's held-out weathers.
fn miou(model: &Autoencoder, manifest: &Manifest) -> (f64, f64) {
    let held_out = manifest
        .dataset
        .as_ref()
        .map_or(vec![Weather::Sunset], |s| s.held_out_weather.clone());
    let r = evaluate(
        model,
        manifest.reads,
        test_set(),
        &held_out,
        &device(),
        |_| {},
    );
    (r.seen.miou, r.held_out.miou)
}

#[test]
fn thresholds_follow_from_the_measurements() {
    let encoders = shipped_encoders();
    assert!(encoders.len() >= 2, "{encoders:?}");
    for model in &encoders {
        assert!(
            model.join("model.safetensors").is_file(),
            "{}: shipped without its decoder",
            model.display()
        );
        let r = regression(model);
        assert!(!r.measured.date.is_empty());
        for (min, measured) in [
            (r.min_seen_miou, r.measured.seen_miou),
            (r.min_held_out_miou, r.measured.held_out_miou),
        ] {
            assert!(
                (min - (measured - MARGIN)).abs() < 1e-9,
                "{}: threshold {min} is not the measurement {measured} less {MARGIN}",
                model.display()
            );
        }
    }
}

#[test]
fn every_shipped_encoder_keeps_its_iou() {
    for model in shipped_encoders() {
        let r = regression(&model);
        let (m, manifest) = load_model(&model).unwrap();
        let (seen, held_out) = miou(&m, &manifest);
        println!(
            "{}: mean IoU seen {seen:.4}, held out {held_out:.4} (thresholds {:.4}, {:.4}), {} frames",
            model.display(),
            r.min_seen_miou,
            r.min_held_out_miou,
            test_set().len()
        );
        assert!(
            seen >= r.min_seen_miou && held_out >= r.min_held_out_miou,
            "{}: mean IoU seen {seen:.4}, held out {held_out:.4} against {:.4}, {:.4}",
            model.display(),
            r.min_seen_miou,
            r.min_held_out_miou
        );
    }
}

/// The decoder's file holds the very encoder the actors load (`encoder.safetensors`), so that
/// what `perception eval` measures is the latent the policies see.
#[test]
fn every_decoder_file_holds_the_encoder_the_actors_load() {
    let frames = &test_set()[..8];
    let rgb: Vec<u8> = frames.iter().flat_map(|f| f.rgb.iter().copied()).collect();
    for model in shipped_encoders() {
        let (m, _) = load_model(&model).unwrap();
        let from_decoder_file = LatentEncoder::from_encoder(&m.encoder).encode(&rgb, frames.len());
        let loaded = LatentEncoder::load(&model)
            .unwrap()
            .encode(&rgb, frames.len());
        assert!(
            from_decoder_file == loaded,
            "{}: the encoder in model.safetensors is not encoder.safetensors'",
            model.display()
        );
    }
}

#[test]
fn an_untrained_model_fails_every_threshold() {
    let fresh = Autoencoder::seeded(Preset::Tiny.widths(), 3, &device());
    let manifest = Manifest::new("tiny", Preset::Tiny.widths(), None, 0, 3);
    let (seen, held_out) = miou(&fresh, &manifest);
    for model in shipped_encoders() {
        let r = regression(&model);
        assert!(
            seen < r.min_seen_miou && held_out < r.min_held_out_miou,
            "an untrained model passes {}: {seen:.4}, {held_out:.4}",
            model.display()
        );
    }
}
