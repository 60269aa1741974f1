//! `latentdrive perception bench`: encoder speed at batch 1 and 16, and training-step time, per
//! width preset.

use crate::dataset::{Frame, FrameInfo};
use crate::encoder::LatentEncoder;
use crate::fast_train::StageTime;
use crate::train::Trainer;
use latentdrive_common::classes::NUM_CLASSES;
use latentdrive_common::config::{PerceptionConfig, TrackKind, Weather};
use latentdrive_sim::{LABEL_BYTES, RGB_BYTES};
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct PresetBench {
    pub widths: [usize; 5],
    /// The inference path actors use ([`crate::fast`]).
    pub encode_ms_per_image_batch1: f64,
    pub encode_ms_per_image_batch16: f64,
    /// burn's own forward, the same function.
    pub burn_encode_ms_per_image_batch1: f64,
    pub burn_encode_ms_per_image_batch16: f64,
    /// The training path (`crate::fast_train`).
    pub train_step_seconds_batch16: f64,
    /// burn's autodiff and Adam, the same step.
    pub burn_train_step_seconds_batch16: f64,
    /// The training path's step by stage (encoder, decoder, loss), seconds per step.
    pub train_stages_batch16: Vec<StageTime>,
}

#[derive(Clone, Debug, Serialize)]
pub struct PerceptionBench {
    pub threads: usize,
    pub presets: BTreeMap<String, PresetBench>,
}

/// Untimed calls before each timing (bench/perception_torch.py makes as many).
const WARM_UPS: usize = 3;

fn per_call(reps: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..WARM_UPS {
        f();
    }
    let start = Instant::now();
    for _ in 0..reps {
        f();
    }
    start.elapsed().as_secs_f64() / reps as f64
}

/// Measures every preset named in `presets`; `scale` multiplies the repetitions.
pub fn bench(presets: &[crate::Preset], threads: usize, scale: f64) -> PerceptionBench {
    let reps = |n: usize| ((n as f64 * scale).ceil() as usize).max(1);
    let rgb: Vec<u8> = (0..16 * RGB_BYTES).map(|i| (i * 7 % 251) as u8).collect();
    let frames: Vec<Frame> = (0..16)
        .map(|k| Frame {
            info: FrameInfo {
                track: TrackKind::Straight,
                weather: Weather::Clear,
                seed: k,
                episode: 0,
                step: 0,
            },
            rgb: rgb[k as usize * RGB_BYTES..(k as usize + 1) * RGB_BYTES].to_vec(),
            labels: (0..LABEL_BYTES)
                .map(|i| (i / 1300 % NUM_CLASSES) as u8)
                .collect(),
        })
        .collect();
    let refs: Vec<&Frame> = frames.iter().collect();
    let mut out = BTreeMap::new();
    for &preset in presets {
        let enc = LatentEncoder::untrained(preset.widths(), 1);
        let b1 = per_call(reps(40), || {
            std::hint::black_box(enc.encode(&rgb[..RGB_BYTES], 1));
        });
        let b16 = per_call(reps(8), || {
            std::hint::black_box(enc.encode(&rgb, 16));
        });
        let burn_b1 = per_call(reps(40), || {
            std::hint::black_box(enc.encode_reference(&rgb[..RGB_BYTES], 1));
        });
        let burn_b16 = per_call(reps(8), || {
            std::hint::black_box(enc.encode_reference(&rgb, 16));
        });
        let cfg = PerceptionConfig {
            preset: preset.name().into(),
            batch_size: 16,
            ..PerceptionConfig::default()
        };
        let mut trainer =
            Trainer::new(&cfg, [1.0 / NUM_CLASSES as f64; NUM_CLASSES]).expect("preset is valid");
        let burn_step = per_call(reps(3), || {
            trainer.burn_step_on(&refs);
        });
        // The training path starts over after burn's steps: these are its only steps.
        let steps = reps(3) + WARM_UPS;
        let step = per_call(steps - WARM_UPS, || {
            trainer.step_on(&refs);
        });
        let stages = trainer
            .stage_times()
            .into_iter()
            .map(|s| StageTime {
                forward_seconds: s.forward_seconds / steps as f64,
                backward_seconds: s.backward_seconds / steps as f64,
                ..s
            })
            .collect();
        out.insert(
            preset.name().to_string(),
            PresetBench {
                widths: preset.widths().0,
                encode_ms_per_image_batch1: b1 * 1e3,
                encode_ms_per_image_batch16: b16 * 1e3 / 16.0,
                burn_encode_ms_per_image_batch1: burn_b1 * 1e3,
                burn_encode_ms_per_image_batch16: burn_b16 * 1e3 / 16.0,
                train_step_seconds_batch16: step,
                burn_train_step_seconds_batch16: burn_step,
                train_stages_batch16: stages,
            },
        );
    }
    PerceptionBench {
        threads,
        presets: out,
    }
}
