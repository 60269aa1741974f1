//! The encoder's inference path computes burn's forward: the same latents to float rounding,
//! for the shipped encoders (trained BatchNorm statistics) and for every width preset, at
//! batch 1 and 16.

use latentdrive_common::Rng;
use latentdrive_perception::{LatentEncoder, Preset};
use latentdrive_sim::RGB_BYTES;
use std::path::Path;

fn images(n: usize, seed: u64) -> Vec<u8> {
    let mut rng = Rng::new(seed);
    // Smooth-ish images: a random gradient plus noise, so activations are not all saturated.
    let (gx, gy) = (rng.range(0.0, 1.5), rng.range(0.0, 1.5));
    (0..n * RGB_BYTES)
        .map(|i| {
            let p = (i % RGB_BYTES) / 3;
            let (x, y) = ((p % 128) as f64, (p / 128) as f64);
            (x * gx + y * gy + rng.range(0.0, 60.0)).clamp(0.0, 255.0) as u8
        })
        .collect()
}

/// Largest |fast − reference| relative to the largest |reference|.
fn relative_gap(enc: &LatentEncoder, rgb: &[u8], batch: usize) -> f64 {
    let fast = enc.encode(rgb, batch);
    let reference = enc.encode_reference(rgb, batch);
    assert_eq!(fast.len(), reference.len());
    let scale = reference.iter().fold(0f32, |m, x| m.max(x.abs())) as f64;
    let gap = fast
        .iter()
        .zip(&reference)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs())) as f64;
    assert!(scale > 0.0 && fast.iter().all(|x| x.is_finite()));
    gap / scale
}

#[test]
fn the_shipped_encoders_give_burns_latents() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for model in ["models/encoder-default", "models/encoder-augmented"] {
        let enc = LatentEncoder::load(&root.join(model)).unwrap();
        for batch in [1, 16] {
            let gap = relative_gap(&enc, &images(batch, 7), batch);
            assert!(gap < 1e-4, "{model}, batch {batch}: relative gap {gap:e}");
        }
        // Batching changes nothing: image 3 alone gives its row of the batch.
        let rgb = images(16, 9);
        let all = enc.encode(&rgb, 16);
        let one = enc.encode(&rgb[3 * RGB_BYTES..4 * RGB_BYTES], 1);
        let row = &all[3 * 64..4 * 64];
        let gap = one
            .iter()
            .zip(row)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            gap < 1e-4,
            "{model}: batch of one vs row of sixteen: {gap:e}"
        );
    }
}

#[test]
fn every_preset_gives_burns_latents() {
    for preset in Preset::ALL {
        let enc = LatentEncoder::untrained(preset.widths(), 3);
        let gap = relative_gap(&enc, &images(2, 11), 2);
        assert!(gap < 1e-4, "{preset}: relative gap {gap:e}");
    }
}
