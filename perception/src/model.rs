//! The encoder–decoder of SPEC.md (no skip connections), counted in the paper's layers.
//!
//! Encoder, layers 1–15: conv(3→C1)·LeakyReLU, four times conv·BatchNorm·LeakyReLU
//! (C1→…→C5), then conv(C5→64, kernel 4, stride 1, padding 0): 128→64→32→16→8→4→1, the last
//! output being the 64-float latent. Decoder from layer 16: transposed conv(64→C5, kernel 4,
//! stride 1, padding 0) 1→4, then transposed convs (kernel 4, stride 2, padding 1) with
//! BatchNorm and LeakyReLU between, 4→…→128, the last to 13 channels, softmax.

use burn::module::{ModuleVisitor, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::{leaky_relu, log_softmax, softmax};
use latentdrive_common::classes::NUM_CLASSES;
use serde::{Deserialize, Serialize};

/// burn draws its initializations from one process-wide generator, and lazily (at a
/// parameter's first use): seeding it, building and drawing every parameter under this lock
/// makes a fresh model a function of its seed alone, whatever other threads build or use at
/// the same time (tests run side by side; so may trainers in one process).
static SEEDED: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Draws every lazily initialized parameter, in the module's order (that of the forward pass).
struct Materialize;

impl ModuleVisitor for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// Builds with burn's generator seeded with `seed`, holding [`SEEDED`] until every parameter
/// is drawn.
fn seeded<T: Module>(seed: u64, device: &Device, build: impl FnOnce() -> T) -> T {
    let _guard = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    let module = build();
    module.visit(&mut Materialize);
    module
}

/// Size of the latent state.
pub const LATENT: usize = 64;
/// LeakyReLU negative slope.
pub const SLOPE: f64 = 0.2;

/// Channel widths C1..C5.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Widths(pub [usize; 5]);

/// Named width presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// DCGAN's widths (64, 128, 256, 512, 512).
    Full,
    /// Half of them (32, 64, 128, 256, 256).
    Slim,
    /// A quarter (16, 32, 64, 128, 128).
    Tiny,
}

impl Preset {
    pub const ALL: [Preset; 3] = [Preset::Full, Preset::Slim, Preset::Tiny];

    pub fn widths(self) -> Widths {
        match self {
            Preset::Full => Widths([64, 128, 256, 512, 512]),
            Preset::Slim => Widths([32, 64, 128, 256, 256]),
            Preset::Tiny => Widths([16, 32, 64, 128, 128]),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Preset::Full => "full",
            Preset::Slim => "slim",
            Preset::Tiny => "tiny",
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown preset `{s}` (expected full, slim or tiny)"))
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn down(cin: usize, cout: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [4, 4])
        .with_stride([2, 2])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(device)
}

fn up(cin: usize, cout: usize, device: &Device) -> ConvTranspose2d {
    ConvTranspose2dConfig::new([cin, cout], [4, 4])
        .with_stride([2, 2])
        .with_padding([1, 1])
        .init(device)
}

/// Layers 1–15.
#[derive(Module, Debug)]
pub struct Encoder {
    /// Layers 1, 3, 6, 9, 12: the stride-2 convolutions.
    convs: Vec<Conv2d>,
    /// Layers 4, 7, 10, 13.
    norms: Vec<BatchNorm>,
    /// Layer 15: 4×4 → 1×1×64.
    head: Conv2d,
}

impl Encoder {
    /// A freshly initialized encoder, a function of `seed` (see [`SEEDED`]).
    pub fn seeded(widths: Widths, seed: u64, device: &Device) -> Self {
        seeded(seed, device, || Encoder::build(widths, device))
    }

    /// An encoder to load weights into (initialized with seed 0).
    pub fn empty(widths: Widths, device: &Device) -> Self {
        Encoder::seeded(widths, 0, device)
    }

    /// Draws from burn's generator: only under [`SEEDED`].
    fn build(widths: Widths, device: &Device) -> Self {
        let w = widths.0;
        let mut convs = vec![down(3, w[0], device)];
        let mut norms = Vec::new();
        for k in 0..4 {
            convs.push(down(w[k], w[k + 1], device));
            norms.push(BatchNormConfig::new(w[k + 1]).init(device));
        }
        let head = Conv2dConfig::new([w[4], LATENT], [4, 4]).init(device);
        Encoder { convs, norms, head }
    }

    /// `[B, 3, 128, 128]` in [-1, 1] → the feature maps after each stage, then the latent
    /// `[B, 64, 1, 1]`.
    pub fn stages(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        let mut out = Vec::with_capacity(6);
        let mut x = leaky_relu(self.convs[0].forward(x), SLOPE);
        out.push(x.clone());
        for (conv, norm) in self.convs[1..].iter().zip(&self.norms) {
            x = leaky_relu(norm.forward(conv.forward(x)), SLOPE);
            out.push(x.clone());
        }
        out.push(self.head.forward(x));
        out
    }

    /// The stride-2 convolutions, the BatchNorms after all but the first, and the head (for
    /// the inference and training paths, [`crate::fast`], [`crate::fast_train`]).
    pub fn parts(&self) -> (&[Conv2d], &[BatchNorm], &Conv2d) {
        (&self.convs, &self.norms, &self.head)
    }

    /// As [`Encoder::parts`], to write trained values back.
    pub fn parts_mut(&mut self) -> (&mut [Conv2d], &mut [BatchNorm], &mut Conv2d) {
        (&mut self.convs, &mut self.norms, &mut self.head)
    }

    /// `[B, 3, 128, 128]` in [-1, 1] → latent `[B, 64]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let mut x = leaky_relu(self.convs[0].forward(x), SLOPE);
        for (conv, norm) in self.convs[1..].iter().zip(&self.norms) {
            x = leaky_relu(norm.forward(conv.forward(x)), SLOPE);
        }
        self.head.forward(x).flatten(1, 3)
    }
}

/// Layers 16 on.
#[derive(Module, Debug)]
pub struct Decoder {
    /// 1×1×64 → 4×4×C5.
    head: ConvTranspose2d,
    /// 4→8→16→32→64→128; the last to 13 channels.
    ups: Vec<ConvTranspose2d>,
    /// After the head and after every up-convolution but the last.
    norms: Vec<BatchNorm>,
}

impl Decoder {
    /// Draws from burn's generator: only under [`SEEDED`].
    fn build(widths: Widths, device: &Device) -> Self {
        let w = widths.0;
        let head = ConvTranspose2dConfig::new([LATENT, w[4]], [4, 4]).init(device);
        let mut ups = Vec::new();
        let mut norms = vec![BatchNormConfig::new(w[4]).init(device)];
        for k in (0..4).rev() {
            ups.push(up(w[k + 1], w[k], device));
            norms.push(BatchNormConfig::new(w[k]).init(device));
        }
        ups.push(up(w[0], NUM_CLASSES, device));
        Decoder { head, ups, norms }
    }

    /// The head, the up-convolutions and the BatchNorms (the first after the head, then one
    /// after every up-convolution but the last), for [`crate::fast_train`].
    pub fn parts(&self) -> (&ConvTranspose2d, &[ConvTranspose2d], &[BatchNorm]) {
        (&self.head, &self.ups, &self.norms)
    }

    /// As [`Decoder::parts`], to write trained values back.
    pub fn parts_mut(
        &mut self,
    ) -> (
        &mut ConvTranspose2d,
        &mut [ConvTranspose2d],
        &mut [BatchNorm],
    ) {
        (&mut self.head, &mut self.ups, &mut self.norms)
    }

    /// Latent `[B, 64]` → class logits `[B, 13, 128, 128]` and the maps before them.
    pub fn stages(&self, z: Tensor<2>) -> Vec<Tensor<4>> {
        let [b, c] = z.dims();
        let mut out = Vec::with_capacity(6);
        let mut x = leaky_relu(
            self.norms[0].forward(self.head.forward(z.reshape([b, c, 1, 1]))),
            SLOPE,
        );
        out.push(x.clone());
        let last = self.ups.len() - 1;
        for (k, conv) in self.ups.iter().enumerate() {
            x = conv.forward(x);
            if k < last {
                x = leaky_relu(self.norms[k + 1].forward(x), SLOPE);
            }
            out.push(x.clone());
        }
        out
    }

    /// Latent `[B, 64]` → class logits `[B, 13, 128, 128]`.
    pub fn forward(&self, z: Tensor<2>) -> Tensor<4> {
        self.stages(z).pop().expect("the decoder has layers")
    }
}

/// Encoder and decoder.
#[derive(Module, Debug)]
pub struct Autoencoder {
    pub encoder: Encoder,
    pub decoder: Decoder,
}

impl Autoencoder {
    /// A freshly initialized model, a function of `seed` (see [`SEEDED`]).
    pub fn seeded(widths: Widths, seed: u64, device: &Device) -> Self {
        seeded(seed, device, || Autoencoder {
            encoder: Encoder::build(widths, device),
            decoder: Decoder::build(widths, device),
        })
    }

    /// A model to load weights into (initialized with seed 0).
    pub fn empty(widths: Widths, device: &Device) -> Self {
        Autoencoder::seeded(widths, 0, device)
    }

    /// Class logits `[B, 13, H, W]`.
    pub fn logits(&self, x: Tensor<4>) -> Tensor<4> {
        self.decoder.forward(self.encoder.forward(x))
    }

    /// Per-pixel class probabilities (the paper's softmax output).
    pub fn probabilities(&self, x: Tensor<4>) -> Tensor<4> {
        softmax(self.logits(x), 1)
    }
}

/// The paper's loss: per-pixel cross-entropy weighted by class,
/// `L_i = −Σ_j t_ij · log p_ij · w_j`, averaged over the pixels.
/// `logits` `[B, 13, H, W]`, `labels` `[B, H, W]` class ids, `weights` `[13]`.
pub fn weighted_cross_entropy(
    logits: Tensor<4>,
    labels: Tensor<3, Int>,
    weights: Tensor<1>,
) -> Tensor<1> {
    let [b, _, h, w] = logits.dims();
    let log_p = log_softmax(logits, 1);
    let target = labels.clone().reshape([b, 1, h, w]);
    let picked = log_p.gather(1, target).reshape([b * h * w]);
    let w_pix = weights.select(0, labels.reshape([b * h * w]));
    (picked * w_pix).neg().mean()
}
