//! Segmentation quality: per-class IoU, mean IoU over the classes present, pixel accuracy.

use crate::dataset::Frame;
use crate::encoder::rgb_to_tensor;
use crate::model::Autoencoder;
use burn::prelude::*;
use latentdrive_common::Class;
use latentdrive_common::classes::NUM_CLASSES;
use latentdrive_common::config::Weather;
use latentdrive_sim::{LABEL_BYTES, RGB_BYTES};
use serde::Serialize;
use std::collections::BTreeMap;

/// Pixel counts by (true class, predicted class).
#[derive(Clone, Debug, PartialEq)]
pub struct Confusion(pub [[u64; NUM_CLASSES]; NUM_CLASSES]);

impl Default for Confusion {
    fn default() -> Self {
        Confusion([[0; NUM_CLASSES]; NUM_CLASSES])
    }
}

/// One split's figures.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SplitReport {
    pub frames: usize,
    /// Mean IoU over the classes present in the ground truth.
    pub miou: f64,
    pub pixel_acc: f64,
    /// IoU of each class present, by snake_case name.
    pub iou: BTreeMap<String, f64>,
}

impl Confusion {
    pub fn add(&mut self, truth: &[u8], pred: &[u8]) {
        for (&t, &p) in truth.iter().zip(pred) {
            if (t as usize) < NUM_CLASSES && (p as usize) < NUM_CLASSES {
                self.0[t as usize][p as usize] += 1;
            }
        }
    }

    pub fn report(&self, frames: usize) -> SplitReport {
        let m = &self.0;
        let total: u64 = m.iter().flatten().sum();
        let correct: u64 = (0..NUM_CLASSES).map(|c| m[c][c]).sum();
        let mut iou = BTreeMap::new();
        for (c, row) in m.iter().enumerate() {
            let truth: u64 = row.iter().sum();
            if truth == 0 {
                continue;
            }
            let predicted: u64 = (0..NUM_CLASSES).map(|t| m[t][c]).sum();
            let tp = row[c];
            let union = truth + predicted - tp;
            iou.insert(Class::ALL[c].name().to_string(), tp as f64 / union as f64);
        }
        let miou = if iou.is_empty() {
            0.0
        } else {
            iou.values().sum::<f64>() / iou.len() as f64
        };
        SplitReport {
            frames,
            miou,
            pixel_acc: if total == 0 {
                0.0
            } else {
                correct as f64 / total as f64
            },
            iou,
        }
    }
}

/// `perception eval`'s JSON.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    pub seen: SplitReport,
    pub held_out: SplitReport,
    pub held_out_weather: Vec<Weather>,
}

/// Predicted class ids (argmax of the logits) of `batch` RGB images.
pub fn predict(model: &Autoencoder, rgb: &[u8], batch: usize, device: &Device) -> Vec<u8> {
    let x = rgb_to_tensor(rgb, batch, device);
    let classes = model.logits(x).argmax(1);
    classes
        .into_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .expect("class ids")
        .into_iter()
        .map(|c| c as u8)
        .collect()
}

/// Confusion of `model` over `frames`, in batches of `batch`; `progress` hears the frames done
/// after each batch.
pub fn confusion(
    model: &Autoencoder,
    frames: &[&Frame],
    batch: usize,
    device: &Device,
    mut progress: impl FnMut(usize),
) -> Confusion {
    let mut conf = Confusion::default();
    let mut done = 0;
    for chunk in frames.chunks(batch.max(1)) {
        let mut rgb = Vec::with_capacity(chunk.len() * RGB_BYTES);
        for f in chunk {
            rgb.extend_from_slice(&f.rgb);
        }
        let pred = predict(model, &rgb, chunk.len(), device);
        for (k, f) in chunk.iter().enumerate() {
            conf.add(&f.labels, &pred[k * LABEL_BYTES..(k + 1) * LABEL_BYTES]);
        }
        done += chunk.len();
        progress(done);
    }
    conf
}

/// Evaluates `model` on `frames`, split by whether their weather is held out; `progress` hears
/// the frames done of all (seen weather first).
pub fn evaluate(
    model: &Autoencoder,
    frames: &[Frame],
    held_out: &[Weather],
    device: &Device,
    mut progress: impl FnMut(usize),
) -> EvalReport {
    let (out, seen): (Vec<&Frame>, Vec<&Frame>) = frames
        .iter()
        .partition(|f| held_out.contains(&f.info.weather));
    let n_seen = seen.len();
    EvalReport {
        seen: confusion(model, &seen, 16, device, &mut progress).report(seen.len()),
        held_out: confusion(model, &out, 16, device, |k| progress(n_seen + k)).report(out.len()),
        held_out_weather: held_out.to_vec(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_and_accuracy_by_hand() {
        let mut c = Confusion::default();
        // truth: road ×3, sidewalk ×1; prediction: road, road, sidewalk, sidewalk.
        c.add(&[7, 7, 7, 8], &[7, 7, 8, 8]);
        let r = c.report(1);
        assert!((r.pixel_acc - 0.75).abs() < 1e-12);
        // road: tp 2, truth 3, predicted 2 → 2/3; sidewalk: tp 1, truth 1, predicted 2 → 1/2.
        assert!((r.iou["road"] - 2.0 / 3.0).abs() < 1e-12);
        assert!((r.iou["sidewalk"] - 0.5).abs() < 1e-12);
        assert_eq!(r.iou.len(), 2, "absent classes are not averaged");
        assert!((r.miou - (2.0 / 3.0 + 0.5) / 2.0).abs() < 1e-12);
    }
}
