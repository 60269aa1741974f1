//! `[perception]`: the encoder–decoder and its training.

use super::{ConfigError, Weather, invalid};
use serde::{Deserialize, Serialize};

/// `[perception]`: the encoder–decoder and its training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerceptionConfig {
    /// Channel widths: "full" (64,128,256,512,512), "slim" (32,…,256) or "tiny" (16,…,128).
    pub preset: String,
    /// Weather presets kept out of training, to measure generalization.
    pub held_out_weather: Vec<Weather>,
    /// Images per training step.
    pub batch_size: usize,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// Training steps.
    pub train_steps: u64,
    /// Save a checkpoint every this many steps.
    pub checkpoint_every: u64,
    /// Seed of the weight initialization and the batch order.
    pub seed: u64,
    /// CPU threads for the neural-network backend (0: all cores).
    pub threads: usize,
    /// Random photometric changes of training images (colour cast, brightness, contrast,
    /// desaturation, haze) so that the latent ignores weather-like changes.
    pub augment: bool,
    /// Share of augmented training images also made dark but for a lamp-lit patch (low light).
    pub augment_dark: f64,
    /// Share of augmented training images also crossed by bright slanted streaks (rain-like).
    pub augment_streaks: f64,
    /// What the model reads: "rgb" (the camera) or "labels" (the label autoencoder).
    pub input: PerceptionInput,
    /// Train the decoder alone on the encoder of `perception train --init`, which is kept bit
    /// for bit (a decoder for a shipped encoder that lacks one).
    pub decoder_only: bool,
}

impl Default for PerceptionConfig {
    /// `[perception]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().perception.clone()
    }
}

impl PerceptionConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !["full", "slim", "tiny"].contains(&self.preset.as_str()) {
            return Err(invalid(
                "perception.preset",
                format!("`{}` is not full, slim or tiny", self.preset),
            ));
        }
        if self.held_out_weather.len() >= Weather::ALL.len() {
            return Err(invalid(
                "perception.held_out_weather",
                "must leave a weather to train on",
            ));
        }
        if self.batch_size == 0 {
            return Err(invalid("perception.batch_size", "must be at least 1"));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate < 1.0) {
            return Err(invalid("perception.learning_rate", "must be in (0, 1)"));
        }
        if self.checkpoint_every == 0 {
            return Err(invalid("perception.checkpoint_every", "must be at least 1"));
        }
        for (key, share) in [
            ("perception.augment_dark", self.augment_dark),
            ("perception.augment_streaks", self.augment_streaks),
        ] {
            if !(0.0..=1.0).contains(&share) {
                return Err(invalid(key, "must be a share in [0, 1]"));
            }
            if share > 0.0 && !self.augment {
                return Err(invalid(key, "needs `augment = true`"));
            }
        }
        Ok(())
    }
}

/// What a perception model reads: the camera image, or (the label autoencoder, whose IoU is
/// the ceiling of any RGB encoder with the same bottleneck) the true label image, drawn in the
/// class colours of [`crate::classes::colorize`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PerceptionInput {
    #[default]
    Rgb,
    Labels,
}
