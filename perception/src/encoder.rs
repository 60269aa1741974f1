//! The exported encoder, as actors use it: `encode(batch of RGB) -> [batch, 64]`.

use crate::fast::FastEncoder;
use crate::model::{Encoder, LATENT, Widths};
use crate::store::{Manifest, Naming, StoreError, load_weights};
use burn::module::Module;
use burn::prelude::*;
use latentdrive_common::classes::colorize_into;
use latentdrive_sim::{IMAGE_SIZE, LABEL_BYTES, RGB_BYTES, VecEnv};
use std::path::Path;

/// The neural-network device: burn's first enabled backend, GPUs before CPUs, unless
/// `BURN_DEVICE` names one. A default build enables only flex (the fastest correct CPU backend
/// measured here); the `wgpu` and `cuda` features add GPU backends.
pub fn device() -> Device {
    Device::default()
}

/// Sets the CPU backend's thread count (0: all cores). Takes effect once per process.
pub fn set_threads(threads: usize) {
    let mut b = rayon::ThreadPoolBuilder::new();
    if threads > 0 {
        b = b.num_threads(threads);
    }
    let _ = b.build_global();
}

/// Threads of the CPU backend's pool.
pub fn threads() -> usize {
    rayon::current_num_threads()
}

/// `batch` HWC RGB images (`batch × 128×128×3` bytes) → `[batch, 3, 128, 128]` in [-1, 1].
pub fn rgb_to_tensor(rgb: &[u8], batch: usize, device: &Device) -> Tensor<4> {
    assert_eq!(rgb.len(), batch * RGB_BYTES, "expected {batch} RGB images");
    let plane = LABEL_BYTES;
    let mut out = vec![0f32; batch * 3 * plane];
    for b in 0..batch {
        let img = &rgb[b * RGB_BYTES..(b + 1) * RGB_BYTES];
        let dst = &mut out[b * 3 * plane..(b + 1) * 3 * plane];
        for (p, px) in img.chunks_exact(3).enumerate() {
            dst[p] = px[0] as f32 / 127.5 - 1.0;
            dst[plane + p] = px[1] as f32 / 127.5 - 1.0;
            dst[2 * plane + p] = px[2] as f32 / 127.5 - 1.0;
        }
    }
    let s = IMAGE_SIZE as usize;
    Tensor::from_data(TensorData::new(out, [batch, 3, s, s]), device)
}

/// The frames an encoder reads of `env`'s environments, in order: their cameras, or with
/// `labels` (an encoder that [reads labels](LatentEncoder::reads_labels)) their label images in
/// the class colours, built in `buf`.
pub fn env_frames<'a>(labels: bool, env: &'a VecEnv, buf: &'a mut Vec<u8>) -> &'a [u8] {
    if !labels {
        return env.rgb_batch();
    }
    buf.clear();
    for j in 0..env.len() {
        colorize_into(env.labels(j), buf);
    }
    buf
}

/// An encoder ready for inference: [`LatentEncoder::encode`] runs the inference path
/// ([`FastEncoder`]); [`LatentEncoder::encode_reference`] burn's own forward, the same function.
pub struct LatentEncoder {
    encoder: Encoder,
    fast: FastEncoder,
    device: Device,
    pub manifest: Option<Manifest>,
}

impl LatentEncoder {
    /// Loads `encoder.safetensors` (PyTorch naming) of a model folder.
    pub fn load(dir: &Path) -> Result<LatentEncoder, StoreError> {
        let manifest = Manifest::load(dir)?;
        let device = device();
        let mut encoder = Encoder::empty(manifest.widths, &device);
        load_weights(
            &mut encoder,
            &dir.join(&manifest.encoder_weights),
            Naming::PyTorch,
        )?;
        Ok(LatentEncoder::with(encoder.valid(), device, Some(manifest)))
    }

    /// An encoder with freshly initialized weights (tests and benchmarks).
    pub fn untrained(widths: Widths, seed: u64) -> LatentEncoder {
        let device = device();
        let encoder = Encoder::seeded(widths, seed, &device).valid();
        LatentEncoder::with(encoder, device, None)
    }

    /// From an encoder (e.g. one being trained).
    pub fn from_encoder(encoder: &Encoder) -> LatentEncoder {
        let device = device();
        LatentEncoder::with(encoder.valid().to_device(&device), device, None)
    }

    fn with(encoder: Encoder, device: Device, manifest: Option<Manifest>) -> LatentEncoder {
        LatentEncoder {
            fast: FastEncoder::new(&encoder),
            encoder,
            device,
            manifest,
        }
    }

    /// Threads of the CPU backend's pool.
    pub fn threads() -> usize {
        rayon::current_num_threads()
    }

    /// Whether it reads label images in the class colours (the label autoencoder's encoder),
    /// not the camera: its manifest's `reads`.
    pub fn reads_labels(&self) -> bool {
        self.manifest
            .as_ref()
            .is_some_and(|m| m.reads == latentdrive_common::config::PerceptionInput::Labels)
    }

    /// `batch` HWC RGB images → `batch × 64` latents, row-major.
    pub fn encode(&self, rgb: &[u8], batch: usize) -> Vec<f32> {
        if batch == 0 {
            return Vec::new();
        }
        self.fast.encode(rgb, batch)
    }

    /// As [`LatentEncoder::encode`], into `out` (cleared first; no allocation once the inference
    /// path's buffers have the batch's size).
    pub fn encode_into(&self, rgb: &[u8], batch: usize, out: &mut Vec<f32>) {
        self.fast.encode_into(rgb, batch, out);
    }

    /// The matrix library's allocations in one encode of `batch` images, at most (see
    /// [`FastEncoder::matrix_products`]).
    pub fn matrix_products(&self, batch: usize) -> usize {
        self.fast.matrix_products(batch)
    }

    /// The same latents through burn's own forward (for tests and benchmarks).
    pub fn encode_reference(&self, rgb: &[u8], batch: usize) -> Vec<f32> {
        if batch == 0 {
            return Vec::new();
        }
        let x = rgb_to_tensor(rgb, batch, &self.device);
        let z = self.encoder.forward(x);
        let out = z
            .into_data()
            .try_into_vec::<f32>()
            .expect("latents are f32");
        debug_assert_eq!(out.len(), batch * LATENT);
        out
    }
}
