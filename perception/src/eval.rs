//! Segmentation quality: per-class IoU, mean IoU over the classes present, pixel accuracy.

use crate::dataset::Frame;
use crate::encoder::rgb_to_tensor;
use crate::model::Autoencoder;
use burn::prelude::*;
use latentdrive_common::Class;
use latentdrive_common::classes::NUM_CLASSES;
use latentdrive_common::classes::colorize;
use latentdrive_common::config::{PerceptionInput, Weather};
use latentdrive_sim::{LABEL_BYTES, RGB_BYTES};
use serde::Serialize;
use std::borrow::Cow;
use std::collections::BTreeMap;

/// What a model reading `input` is shown of `frame`: its camera image, or its label image in
/// the class colours (the label autoencoder).
pub fn model_input(input: PerceptionInput, frame: &Frame) -> Cow<'_, [u8]> {
    match input {
        PerceptionInput::Rgb => Cow::Borrowed(&frame.rgb),
        PerceptionInput::Labels => Cow::Owned(colorize(&frame.labels)),
    }
}

/// `frames` grouped by weather, in [`Weather::ALL`]'s order; weathers without frames left out.
pub fn frames_by_weather(frames: &[Frame]) -> Vec<(Weather, Vec<&Frame>)> {
    Weather::ALL
        .into_iter()
        .map(|w| {
            (
                w,
                frames
                    .iter()
                    .filter(|f| f.info.weather == w)
                    .collect::<Vec<_>>(),
            )
        })
        .filter(|(_, of_w)| !of_w.is_empty())
        .collect()
}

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

    /// Adds `other`'s counts.
    pub fn merge(&mut self, other: &Confusion) {
        for (row, o) in self.0.iter_mut().zip(&other.0) {
            for (x, y) in row.iter_mut().zip(o) {
                *x += y;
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
    /// Each weather of the data set alone, by name.
    pub by_weather: BTreeMap<String, SplitReport>,
    /// The label autoencoder's figures on the same frames, when `perception eval --ceiling`
    /// names one: labels are the same in every weather, so one split.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ceiling: Option<Ceiling>,
}

/// The label autoencoder's figures: the IoU no RGB encoder with the same bottleneck can pass.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Ceiling {
    /// Its model folder.
    pub model: String,
    #[serde(flatten)]
    pub report: SplitReport,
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

/// Confusion of `model` (reading `input`) over `frames`, in batches of `batch`; `progress`
/// hears the frames done after each batch.
pub fn confusion(
    model: &Autoencoder,
    input: PerceptionInput,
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
            rgb.extend_from_slice(&model_input(input, f));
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

/// Evaluates `model` (reading `input`) on `frames`, weather by weather, and split by whether
/// their weather is held out; `progress` hears the frames done of all.
pub fn evaluate(
    model: &Autoencoder,
    input: PerceptionInput,
    frames: &[Frame],
    held_out: &[Weather],
    device: &Device,
    mut progress: impl FnMut(usize),
) -> EvalReport {
    let (mut seen, mut out) = (Confusion::default(), Confusion::default());
    let (mut n_seen, mut n_out) = (0, 0);
    let mut by_weather = BTreeMap::new();
    let mut done = 0;
    for (w, of_w) in frames_by_weather(frames) {
        let c = confusion(model, input, &of_w, 16, device, |k| progress(done + k));
        done += of_w.len();
        if held_out.contains(&w) {
            out.merge(&c);
            n_out += of_w.len();
        } else {
            seen.merge(&c);
            n_seen += of_w.len();
        }
        by_weather.insert(w.name().to_string(), c.report(of_w.len()));
    }
    EvalReport {
        seen: seen.report(n_seen),
        held_out: out.report(n_out),
        held_out_weather: held_out.to_vec(),
        by_weather,
        ceiling: None,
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

    #[test]
    fn merged_confusions_count_both() {
        let (mut a, mut b) = (Confusion::default(), Confusion::default());
        a.add(&[7, 7], &[7, 8]);
        b.add(&[8, 7], &[8, 7]);
        a.merge(&b);
        let mut whole = Confusion::default();
        whole.add(&[7, 7, 8, 7], &[7, 8, 8, 7]);
        assert_eq!(a, whole);
    }
}
