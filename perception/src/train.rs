//! Training the encoder–decoder with the weighted per-pixel cross-entropy and Adam, with
//! metrics, checkpoints, resumption and a picture of predictions on held-out frames.
//!
//! A model folder holds `model.safetensors` (encoder and decoder, burn naming),
//! `encoder.safetensors` (the encoder alone, PyTorch naming), `manifest.json`, `metrics.csv`,
//! `grid.png` and `checkpoint/` (weights, Adam's state, step) to resume from.

use crate::augment::Extra;
use crate::dataset::{
    Dataset, DatasetError, DatasetStats, Frame, class_weights, count_classes, read_dataset,
};
use crate::encoder::{LatentEncoder, device, rgb_to_tensor};
use crate::eval::{SplitReport, confusion, frames_by_weather, model_input, predict};
use crate::fast_train::FastTrain;
use crate::model::{Autoencoder, Preset, weighted_cross_entropy};
use crate::store::{Manifest, Naming, StoreError, load_weights, save_weights, write_atomic};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use latentdrive_common::Rng;
use latentdrive_common::classes::{NUM_CLASSES, colorize};
use latentdrive_common::config::{self, PerceptionConfig, PerceptionInput, Weather};
use latentdrive_common::image::{ImageError, hstack, vstack, write_rgb_png};
use latentdrive_sim::{IMAGE_SIZE, LABEL_BYTES, RGB_BYTES};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
}

/// Adam's state in a checkpoint (the training path's; burn's `optimizer.bin` before).
const ADAM_FILE: &str = "adam.bin";

/// Frames by role: trained on, validated on (seen weather, held-out episodes), and of
/// held-out weather.
pub struct Split<'a> {
    pub train: Vec<&'a Frame>,
    pub val_seen: Vec<&'a Frame>,
    pub held_out: Vec<&'a Frame>,
}

/// One episode in ten of the seen weather is kept for validation.
pub fn split<'a>(frames: &'a [Frame], held_out: &[Weather]) -> Split<'a> {
    let mut s = Split {
        train: Vec::new(),
        val_seen: Vec::new(),
        held_out: Vec::new(),
    };
    for f in frames {
        if held_out.contains(&f.info.weather) {
            s.held_out.push(f);
        } else if f.info.episode % 10 == 9 {
            s.val_seen.push(f);
        } else {
            s.train.push(f);
        }
    }
    s
}

/// Where training stands, for progress bars.
#[derive(Clone, Copy, Debug)]
pub struct TrainProgress {
    pub step: u64,
    pub steps: u64,
    pub loss: f32,
}

/// What `perception train` reports at the end.
#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub steps: u64,
    pub final_loss: f32,
    pub seconds: f64,
    pub seconds_per_step: f64,
    pub val_seen: SplitReport,
    pub val_held_out: SplitReport,
}

/// `checkpoint/state.json`.
#[derive(Serialize, Deserialize)]
struct CheckpointState<C = PerceptionConfig> {
    step: u64,
    config: C,
}

/// A batch of frames as tensors: RGB `[B, 3, 128, 128]` and labels `[B, 128, 128]`.
/// With `augment`, each image gets a random photometric change first (see [`augment`]), then
/// the extra changes with their shares ([`Extra`]).
pub fn batch_tensors(
    frames: &[&Frame],
    device: &Device,
    mut augment: Option<(&mut Rng, Extra)>,
) -> (Tensor<4>, Tensor<3, Int>) {
    let mut rgb = Vec::with_capacity(frames.len() * RGB_BYTES);
    let mut labels = Vec::with_capacity(frames.len() * LABEL_BYTES);
    for f in frames {
        let at = rgb.len();
        rgb.extend_from_slice(&f.rgb);
        if let Some((rng, extra)) = augment.as_mut() {
            self::augment(&mut rgb[at..], rng);
            extra.apply(&mut rgb[at..], rng);
        }
        labels.extend(f.labels.iter().map(|&c| c as i64));
    }
    let s = IMAGE_SIZE as usize;
    (
        rgb_to_tensor(&rgb, frames.len(), device),
        Tensor::from_data(TensorData::new(labels, [frames.len(), s, s]), device),
    )
}

/// A random photometric change of one RGB image, the kind weather makes: per-channel gain
/// (colour cast), brightness, contrast, desaturation and a haze towards a random grey. The
/// labels stay as they are, which teaches the encoder that such changes carry no meaning.
pub fn augment(rgb: &mut [u8], rng: &mut Rng) {
    let gain = [
        rng.range(0.6, 1.4),
        rng.range(0.6, 1.4),
        rng.range(0.6, 1.4),
    ];
    let brightness = rng.range(-0.12, 0.12);
    let contrast = rng.range(0.7, 1.3);
    let desaturate = rng.range(0.0, 0.5);
    let haze = if rng.chance(0.3) {
        rng.range(0.0, 0.45)
    } else {
        0.0
    };
    let haze_level = rng.range(0.55, 0.9);
    for px in rgb.chunks_exact_mut(3) {
        let mut c = [0f64; 3];
        for k in 0..3 {
            let v = px[k] as f64 / 255.0 * gain[k];
            c[k] = (v - 0.5) * contrast + 0.5 + brightness;
        }
        let grey = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
        for (k, v) in c.iter().enumerate() {
            let v = v + (grey - v) * desaturate;
            let v = v + (haze_level - v) * haze;
            px[k] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
}

/// Loss weights of a data set: from its saved statistics, or counted over `train` frames.
pub fn loss_weights(stats: Option<&DatasetStats>, train: &[&Frame]) -> [f64; NUM_CLASSES] {
    if let Some(w) =
        stats.and_then(|s| <[f64; NUM_CLASSES]>::try_from(s.class_weights.as_slice()).ok())
    {
        return w;
    }
    let mut counts = [0u64; NUM_CLASSES];
    for f in train {
        count_classes(&f.labels, &mut counts);
    }
    class_weights(&counts)
}

/// The training loop proper, on frames already in memory: `steps` Adam steps of batch
/// `batch_size` drawn with `seed`, starting from `model` at step `start`.
///
/// Steps run on the training path ([`FastTrain`]); `model` (the burn module saved in
/// checkpoints and evaluated) is brought up to date from it when it is read
/// ([`Trainer::model`]).
pub struct Trainer {
    model: Autoencoder,
    fast: FastTrain,
    /// Whether `model` lags the training path.
    stale: bool,
    /// With `decoder_only`: the frozen encoder, on the inference path, whose latents the
    /// decoder trains on.
    frozen: Option<LatentEncoder>,
    /// burn's optimizer, for [`Trainer::burn_step_on`] (benchmarks) only.
    optimizer: ModuleOptimizer,
    weights: Tensor<1>,
    class_weights: [f32; NUM_CLASSES],
    device: Device,
    pub cfg: PerceptionConfig,
    pub step: u64,
}

impl Trainer {
    pub fn new(cfg: &PerceptionConfig, weights: [f64; NUM_CLASSES]) -> Result<Trainer, TrainError> {
        let preset: Preset = cfg.preset.parse().map_err(TrainError::Invalid)?;
        let device = device().autodiff();
        let model = Autoencoder::seeded(preset.widths(), cfg.seed, &device);
        let class_weights: [f32; NUM_CLASSES] = std::array::from_fn(|k| weights[k] as f32);
        let mut trainer = Trainer {
            fast: FastTrain::new(&model),
            model,
            stale: false,
            frozen: None,
            optimizer: AdamConfig::new().init(),
            weights: Tensor::from_data(
                TensorData::new(class_weights.to_vec(), [NUM_CLASSES]),
                &device,
            ),
            class_weights,
            device,
            cfg: cfg.clone(),
            step: 0,
        };
        // With `decoder_only` the encoder is frozen from the start (until `init_from` or a
        // checkpoint replaces it, freezing that one).
        trainer.freeze_if_decoder_only();
        Ok(trainer)
    }

    /// The model as trained so far (the burn module).
    pub fn model(&mut self) -> &Autoencoder {
        if self.stale {
            self.fast.write_into(&mut self.model);
            self.stale = false;
        }
        &self.model
    }

    /// After `model` changed (loaded, or stepped by burn): the training path starts from it.
    fn model_changed(&mut self) {
        self.fast = FastTrain::new(&self.model);
        self.stale = false;
        self.freeze_if_decoder_only();
    }

    /// With `decoder_only`: the training path trains the decoder alone, on the latents of the
    /// encoder as it is now.
    fn freeze_if_decoder_only(&mut self) {
        if self.cfg.decoder_only {
            self.fast.freeze_encoder();
            self.frozen = Some(LatentEncoder::from_encoder(&self.model.encoder));
        }
    }

    /// The frames of step `step`: a function of the seed and the step alone, so that a resumed
    /// run draws the same batches as an uninterrupted one.
    pub fn batch<'a>(&self, frames: &[&'a Frame], step: u64) -> Vec<&'a Frame> {
        let mut rng = Rng::stream(self.cfg.seed, 1 + step);
        (0..self.cfg.batch_size)
            .map(|_| frames[rng.below(frames.len() as u64) as usize])
            .collect()
    }

    /// The images (augmented when the configuration says so, with the step's own random
    /// stream) and labels of a batch.
    fn batch_bytes(&self, frames: &[&Frame]) -> (Vec<u8>, Vec<u8>) {
        let mut rng = Rng::stream(self.cfg.seed ^ 0xA06, self.step);
        let mut rgb = Vec::with_capacity(frames.len() * RGB_BYTES);
        let mut labels = Vec::with_capacity(frames.len() * LABEL_BYTES);
        let extra = Extra::of(&self.cfg);
        for f in frames {
            let at = rgb.len();
            rgb.extend_from_slice(&model_input(self.cfg.input, f));
            // Photometric changes are the camera's: a label image is never altered.
            if self.cfg.augment && self.cfg.input == PerceptionInput::Rgb {
                augment(&mut rgb[at..], &mut rng);
                extra.apply(&mut rgb[at..], &mut rng);
            }
            labels.extend_from_slice(&f.labels);
        }
        (rgb, labels)
    }

    /// Where the training path's time went since it last started over (per stage, summed).
    pub fn stage_times(&self) -> Vec<crate::fast_train::StageTime> {
        self.fast.stage_times()
    }

    /// One update on `frames` on the training path; returns the loss before it.
    pub fn step_on(&mut self, frames: &[&Frame]) -> f32 {
        let (rgb, labels) = self.batch_bytes(frames);
        let (n, lr) = (frames.len(), self.cfg.learning_rate);
        let loss = match &self.frozen {
            Some(encoder) => {
                let latent = encoder.encode(&rgb, n);
                self.fast
                    .latent_step(&latent, &labels, n, &self.class_weights, lr)
            }
            None => self.fast.step(&rgb, &labels, n, &self.class_weights, lr),
        };
        self.stale = true;
        self.step += 1;
        loss
    }

    /// The same update with burn's autodiff and Adam (for benchmarks: the training path's
    /// Adam moments start over after it; the whole model, `decoder_only` or not).
    pub fn burn_step_on(&mut self, frames: &[&Frame]) -> f32 {
        let mut rng = Rng::stream(self.cfg.seed ^ 0xA06, self.step);
        let augment = self.cfg.augment.then_some((&mut rng, Extra::of(&self.cfg)));
        let (x, y) = batch_tensors(frames, &self.device, augment);
        let model = self.model().clone();
        let loss = weighted_cross_entropy(model.logits(x), y, self.weights.clone());
        let value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        self.model = self.optimizer.step(self.cfg.learning_rate, model, grads);
        self.model_changed();
        self.step += 1;
        value
    }

    /// The model without autodiff, on the plain device, for evaluation.
    pub fn inference_model(&mut self) -> Autoencoder {
        self.model().valid()
    }

    /// Writes weights, Adam's state and step to `dir/checkpoint` (state file last).
    pub fn save_checkpoint(&mut self, dir: &Path) -> Result<(), TrainError> {
        let ck = dir.join("checkpoint");
        std::fs::create_dir_all(&ck).map_err(|source| TrainError::Io {
            path: ck.clone(),
            source,
        })?;
        save_weights(self.model(), &ck.join("model.safetensors"), Naming::Burn)?;
        write_atomic(&ck.join(ADAM_FILE), &self.fast.adam_state())?;
        // The state file is written last: it is what says the checkpoint is complete.
        let state = CheckpointState {
            step: self.step,
            config: self.cfg.clone(),
        };
        write_atomic(
            &ck.join("state.json"),
            serde_json::to_string_pretty(&state)
                .expect("state")
                .as_bytes(),
        )?;
        Ok(())
    }

    /// Refuses weights of another width preset than the configuration's, naming `source`.
    fn check_preset(&self, preset: &str, source: &Path) -> Result<(), TrainError> {
        if preset == self.cfg.preset {
            return Ok(());
        }
        Err(TrainError::Invalid(format!(
            "{}: a `{preset}` model, the configuration asks for `{}`",
            source.display(),
            self.cfg.preset
        )))
    }

    /// Takes the weights of the trained model folder `dir` (same preset), keeping the fresh
    /// optimizer and step 0. With `decoder_only`, the encoder alone, from `dir`'s
    /// `encoder.safetensors` (the file the actors load; a folder without a decoder will do).
    pub fn init_from(&mut self, dir: &Path) -> Result<(), TrainError> {
        let manifest = Manifest::load(dir)?;
        self.check_preset(&manifest.preset, dir)?;
        if self.cfg.decoder_only {
            load_weights(
                &mut self.model.encoder,
                &dir.join(&manifest.encoder_weights),
                Naming::PyTorch,
            )?;
        } else {
            load_weights(
                &mut self.model,
                &dir.join(&manifest.model_weights),
                Naming::Burn,
            )?;
        }
        self.model_changed();
        Ok(())
    }

    /// Restores weights, optimizer state and step from `dir/checkpoint`, if one is complete.
    pub fn load_checkpoint(&mut self, dir: &Path) -> Result<bool, TrainError> {
        let ck = dir.join("checkpoint");
        let state_path = ck.join("state.json");
        let Ok(text) = std::fs::read_to_string(&state_path) else {
            return Ok(false);
        };
        // A checkpoint of an earlier version may lack keys added since: they take defaults.
        let state = serde_json::from_str::<CheckpointState<serde_json::Value>>(&text)
            .and_then(|s| {
                Ok(CheckpointState {
                    step: s.step,
                    config: config::section_from_json::<PerceptionConfig>(s.config)?,
                })
            })
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", state_path.display())))?;
        self.check_preset(&state.config.preset, &state_path)?;
        if state.config.input != self.cfg.input {
            return Err(TrainError::Invalid(format!(
                "{}: a checkpoint of a model reading {:?}, the configuration reads {:?}",
                state_path.display(),
                state.config.input,
                self.cfg.input
            )));
        }
        if state.config.decoder_only != self.cfg.decoder_only {
            return Err(TrainError::Invalid(format!(
                "{}: a checkpoint with decoder_only = {}, the configuration says {}",
                state_path.display(),
                state.config.decoder_only,
                self.cfg.decoder_only
            )));
        }
        load_weights(&mut self.model, &ck.join("model.safetensors"), Naming::Burn)?;
        self.model_changed();
        let adam_path = ck.join(ADAM_FILE);
        match std::fs::read(&adam_path) {
            Ok(bytes) => self
                .fast
                .restore_adam(&bytes)
                .map_err(|e| TrainError::Invalid(format!("{}: {e}", adam_path.display())))?,
            // A checkpoint of burn's optimizer (before the training path): its weights go on,
            // Adam's moments start over.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => tracing::warn!(
                checkpoint = %ck.display(),
                "no {ADAM_FILE}: a checkpoint of the earlier format; Adam's moments start over"
            ),
            Err(source) => {
                return Err(TrainError::Io {
                    path: adam_path,
                    source,
                });
            }
        }
        self.step = state.step;
        Ok(true)
    }
}

/// A picture of `frames`: one row each, RGB | truth | prediction (of `model` reading `input`).
pub fn prediction_grid(
    model: &Autoencoder,
    input: PerceptionInput,
    frames: &[&Frame],
    path: &Path,
) -> Result<(), TrainError> {
    let device = device();
    let model = model.clone().to_device(&device);
    let mut rows = Vec::new();
    for f in frames {
        let pred = predict(&model, &model_input(input, f), 1, &device);
        let truth = colorize(&f.labels);
        let pred = colorize(&pred);
        let (row, _) = hstack(
            &[
                (&f.rgb, IMAGE_SIZE),
                (&truth, IMAGE_SIZE),
                (&pred, IMAGE_SIZE),
            ],
            IMAGE_SIZE,
            2,
        );
        rows.push(row);
    }
    let width = IMAGE_SIZE * 3 + 4;
    let parts: Vec<(&[u8], u32)> = rows.iter().map(|r| (r.as_slice(), IMAGE_SIZE)).collect();
    let (img, height) = vstack(&parts, width, 2);
    write_rgb_png(path, width, height, &img)?;
    Ok(())
}

/// One picture per weather of `frames` (`grid-<weather>.png` in `dir`, six rows each, spread
/// over the data set): RGB | truth | prediction. Returns the files written.
pub fn weather_grids(
    model: &Autoencoder,
    input: PerceptionInput,
    frames: &[Frame],
    dir: &Path,
) -> Result<Vec<PathBuf>, TrainError> {
    std::fs::create_dir_all(dir).map_err(|source| TrainError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut written = Vec::new();
    for (w, of_w) in frames_by_weather(frames) {
        let path = dir.join(format!("grid-{}.png", w.name()));
        prediction_grid(model, input, &every_nth(&of_w, 6), &path)?;
        written.push(path);
    }
    Ok(written)
}

fn every_nth<'a>(frames: &[&'a Frame], n: usize) -> Vec<&'a Frame> {
    let step = (frames.len() / n.max(1)).max(1);
    frames.iter().step_by(step).take(n).copied().collect()
}

/// Keeps the rows of a metrics CSV up to `step` (a resumed run rewrites what came after its
/// checkpoint).
fn truncate_metrics(path: &Path, step: u64) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .enumerate()
        .filter(|(i, l)| {
            *i == 0
                || l.split(',')
                    .next()
                    .and_then(|s| s.parse::<u64>().ok())
                    .is_some_and(|s| s <= step)
        })
        .map(|(_, l)| l)
        .collect();
    write_atomic(path, (kept.join("\n") + "\n").as_bytes())?;
    Ok(())
}

/// `latentdrive perception train`: trains on `data` into `out`, resuming from its checkpoint
/// when `resume` is set. A fresh run (nothing resumed) starts from the weights of the trained
/// model folder `init` when one is given (fine-tuning: step 0, a new optimizer), otherwise from
/// a random initialization.
// Long because it is the training loop read top to bottom, as CleanRL writes one: resume or
// initialize, then per step the batch, the update, the logged figures and the checkpoint.
pub fn train(
    cfg: &PerceptionConfig,
    data: &Path,
    out: &Path,
    resume: bool,
    init: Option<&Path>,
    mut progress: impl FnMut(TrainProgress),
) -> Result<TrainReport, TrainError> {
    let Dataset { frames, stats } = read_dataset(data)?;
    let held_out = stats
        .as_ref()
        .map_or(cfg.held_out_weather.clone(), |s| s.held_out_weather.clone());
    let parts = split(&frames, &held_out);
    if parts.train.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{}: no frames of training weather",
            data.display()
        )));
    }
    std::fs::create_dir_all(out).map_err(|source| TrainError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    let weights = loss_weights(stats.as_ref(), &parts.train);
    let mut trainer = Trainer::new(cfg, weights)?;
    let metrics_path = out.join("metrics.csv");
    let resumed = resume && trainer.load_checkpoint(out)?;
    if resumed {
        tracing::info!(step = trainer.step, "resumed from checkpoint");
        truncate_metrics(&metrics_path, trainer.step)?;
    } else {
        if cfg.decoder_only && init.is_none() {
            return Err(TrainError::Invalid(
                "perception.decoder_only trains a decoder for a trained encoder: give it with --init DIR".into(),
            ));
        }
        if let Some(dir) = init {
            trainer.init_from(dir)?;
            tracing::info!(model = %dir.display(), "starting from a trained model's weights");
        }
        write_atomic(&metrics_path, b"step,loss,seconds,images_per_sec,val_seen_miou,val_held_out_miou,val_seen_pixel_acc\n")?;
    }
    let preset: Preset = cfg.preset.parse().map_err(TrainError::Invalid)?;
    let mut manifest = Manifest::new(
        &cfg.preset,
        preset.widths(),
        stats.clone(),
        cfg.train_steps,
        cfg.seed,
    );
    manifest.reads = cfg.input;
    // A resumed run started where its first part did; a fresh one from `init`, if given.
    manifest.initialized_from = if resumed {
        Manifest::load(out).ok().and_then(|m| m.initialized_from)
    } else {
        init.map(|p| p.display().to_string())
    };
    manifest.save(out)?;
    let val_seen = every_nth(&parts.val_seen, 64);
    let val_out = every_nth(&parts.held_out, 64);
    let mut csv = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .map_err(|source| TrainError::Io {
            path: metrics_path.clone(),
            source,
        })?;
    let start = Instant::now();
    let first_step = trainer.step;
    let mut loss = f32::NAN;
    let (mut window_loss, mut window_n, mut window_start) = (0.0f64, 0u32, Instant::now());
    let plain = device();
    while trainer.step < cfg.train_steps {
        let batch = trainer.batch(&parts.train, trainer.step);
        loss = trainer.step_on(&batch);
        window_loss += loss as f64;
        window_n += 1;
        progress(TrainProgress {
            step: trainer.step,
            steps: cfg.train_steps,
            loss,
        });
        let checkpoint =
            trainer.step % cfg.checkpoint_every == 0 || trainer.step == cfg.train_steps;
        if trainer.step % 10 == 0 || checkpoint {
            let (mut seen_miou, mut out_miou, mut seen_acc) =
                (String::new(), String::new(), String::new());
            if checkpoint {
                let model = trainer.inference_model().to_device(&plain);
                let s = confusion(&model, cfg.input, &val_seen, 16, &plain, |_| {})
                    .report(val_seen.len());
                let o = confusion(&model, cfg.input, &val_out, 16, &plain, |_| {})
                    .report(val_out.len());
                seen_miou = format!("{:.4}", s.miou);
                out_miou = format!("{:.4}", o.miou);
                seen_acc = format!("{:.4}", s.pixel_acc);
            }
            let secs = window_start.elapsed().as_secs_f64();
            let ips = window_n as f64 * cfg.batch_size as f64 / secs.max(1e-9);
            writeln!(
                csv,
                "{},{:.6},{:.1},{:.2},{},{},{}",
                trainer.step,
                window_loss / window_n as f64,
                start.elapsed().as_secs_f64(),
                ips,
                seen_miou,
                out_miou,
                seen_acc
            )
            .map_err(|source| TrainError::Io {
                path: metrics_path.clone(),
                source,
            })?;
            csv.flush().map_err(|source| TrainError::Io {
                path: metrics_path.clone(),
                source,
            })?;
            (window_loss, window_n, window_start) = (0.0, 0, Instant::now());
        }
        if checkpoint {
            trainer.save_checkpoint(out)?;
        }
    }
    let model = trainer.inference_model().to_device(&plain);
    save_weights(&model, &out.join(&manifest.model_weights), Naming::Burn)?;
    save_weights(
        &model.encoder,
        &out.join(&manifest.encoder_weights),
        Naming::PyTorch,
    )?;
    let mut grid_frames = every_nth(&val_out, 4);
    grid_frames.extend(every_nth(&val_seen, 4));
    prediction_grid(&model, cfg.input, &grid_frames, &out.join("grid.png"))?;
    let seconds = start.elapsed().as_secs_f64();
    let steps_done = trainer.step - first_step;
    Ok(TrainReport {
        steps: trainer.step,
        final_loss: loss,
        seconds,
        seconds_per_step: seconds / steps_done.max(1) as f64,
        val_seen: confusion(&model, cfg.input, &val_seen, 16, &plain, |_| {})
            .report(val_seen.len()),
        val_held_out: confusion(&model, cfg.input, &val_out, 16, &plain, |_| {})
            .report(val_out.len()),
    })
}

/// Loads a trained model folder's encoder and decoder for inference.
pub fn load_model(dir: &Path) -> Result<(Autoencoder, Manifest), StoreError> {
    let manifest = Manifest::load(dir)?;
    let device = device();
    let mut model = Autoencoder::empty(manifest.widths, &device);
    load_weights(&mut model, &dir.join(&manifest.model_weights), Naming::Burn)?;
    Ok((model.valid(), manifest))
}
