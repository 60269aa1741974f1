//! Saving and loading weights (safetensors through burn-store) and the model manifest.

use crate::dataset::DatasetStats;
use crate::model::{LATENT, Widths};
use burn::module::Module;
use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use latentdrive_common::Class;
use latentdrive_common::config::PerceptionInput;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Model file failures; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {reason}")]
    Weights { path: PathBuf, reason: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: invalid manifest: {source}")]
    Manifest {
        path: PathBuf,
        source: serde_json::Error,
    },
}

/// How tensors are named in a weights file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Naming {
    /// burn's own names (`gamma`/`beta` for batch norm).
    Burn,
    /// PyTorch's (`weight`/`bias`), so that `torch` loads the file into the same architecture.
    PyTorch,
}

/// Writes `module`'s tensors to `path` (through a temporary file, so a crash never leaves a
/// half-written file behind).
pub fn save_weights<M: Module + ModuleSnapshot>(
    module: &M,
    path: &Path,
    naming: Naming,
) -> Result<(), StoreError> {
    let tmp = path.with_extension("safetensors.tmp");
    let mut store = SafetensorsStore::from_file(tmp.clone()).metadata("producer", "latentdrive");
    if naming == Naming::PyTorch {
        store = store.with_to_adapter(BurnToPyTorchAdapter);
    }
    module
        .save_into(&mut store)
        .map_err(|e| StoreError::Weights {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
    std::fs::rename(&tmp, path).map_err(|source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Loads `path` into `module`; every tensor of the module must be present with its shape.
pub fn load_weights<M: Module + ModuleSnapshot>(
    module: &mut M,
    path: &Path,
    naming: Naming,
) -> Result<(), StoreError> {
    let err = |reason: String| StoreError::Weights {
        path: path.to_path_buf(),
        reason,
    };
    if !path.exists() {
        return Err(err("no such file".into()));
    }
    let mut store = SafetensorsStore::from_file(path.to_path_buf()).allow_partial(false);
    if naming == Naming::PyTorch {
        store = store.with_from_adapter(PyTorchToBurnAdapter);
    }
    let result = module
        .load_from(&mut store)
        .map_err(|e| err(e.to_string()))?;
    if !result.is_success() || !result.missing.is_empty() {
        return Err(err(format!(
            "does not fit the model: missing {:?}, errors {:?}",
            result.missing, result.errors
        )));
    }
    Ok(())
}

/// What a model folder says about itself (`manifest.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    /// Width preset name, and the widths C1..C5.
    pub preset: String,
    pub widths: Widths,
    /// Input: `[3, 128, 128]` RGB, channels first, `x / 127.5 − 1`.
    pub input: [usize; 3],
    pub input_scaling: String,
    /// What the model reads: the camera, or (the label autoencoder) the label image drawn in
    /// the class colours, scaled the same way. Manifests from before it read the camera.
    #[serde(default)]
    pub reads: PerceptionInput,
    pub latent: usize,
    /// Class ids and names of the 13 output channels.
    pub classes: Vec<(u8, String)>,
    /// Weights file names in the folder.
    pub encoder_weights: String,
    pub model_weights: String,
    pub dataset: Option<DatasetStats>,
    pub train_steps: u64,
    pub seed: u64,
    /// The model folder training started from (`perception train --init`), if not random.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initialized_from: Option<String>,
}

impl Manifest {
    pub const FILE: &'static str = "manifest.json";

    pub fn new(
        preset: &str,
        widths: Widths,
        dataset: Option<DatasetStats>,
        train_steps: u64,
        seed: u64,
    ) -> Self {
        Manifest {
            format: "latentdrive-perception/1".into(),
            preset: preset.into(),
            widths,
            input: [
                3,
                latentdrive_sim::IMAGE_SIZE as usize,
                latentdrive_sim::IMAGE_SIZE as usize,
            ],
            input_scaling: "rgb / 127.5 - 1".into(),
            reads: PerceptionInput::Rgb,
            latent: LATENT,
            classes: Class::ALL
                .iter()
                .map(|c| (c.id(), c.name().to_string()))
                .collect(),
            encoder_weights: "encoder.safetensors".into(),
            model_weights: "model.safetensors".into(),
            dataset,
            train_steps,
            seed,
            initialized_from: None,
        }
    }

    pub fn load(dir: &Path) -> Result<Manifest, StoreError> {
        let path = dir.join(Self::FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| StoreError::Io {
            path: path.clone(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|source| StoreError::Manifest { path, source })
    }

    pub fn save(&self, dir: &Path) -> Result<(), StoreError> {
        let path = dir.join(Self::FILE);
        let text = serde_json::to_string_pretty(self).expect("manifest serializes");
        write_atomic(&path, text.as_bytes())
    }
}

/// Writes a file through a temporary one and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    let tmp = path.with_extension("tmp");
    let io = |source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
