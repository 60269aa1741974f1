//! `latentdrive._latentdrive`: the simulator for the `latentdrive` Python package. One class,
//! `Sim`, around the Rust [`VecEnv`] (N environments, one render submission for all) and,
//! when asked, the latent encoder. The Gymnasium semantics (spaces, `terminated` and
//! `truncated`, auto-reset in the vector env) live in the package's Python code; this module
//! hands over bytes and numbers, and turns every Rust error into a Python exception. Beside it,
//! `q_values`: a policy folder's Q-values by the Rust policy, the reference for the package's
//! PyTorch loader (`latentdrive.policy`).

use latentdrive_common::config::Config;
use latentdrive_perception::LatentEncoder;
use latentdrive_perception::encoder::env_frames;
use latentdrive_policy::folder;
use latentdrive_sim::{Gpu, Scenario, StepInfo, VecEnv};
use pyo3::exceptions::{PyIndexError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use std::path::Path;

/// Environments of one configuration, stepped together.
#[pyclass(unsendable, module = "latentdrive._latentdrive")]
struct Sim {
    env: VecEnv,
    config: Config,
    encoder: Option<LatentEncoder>,
    latents: Vec<f32>,
    /// The label images in the class colours, for an encoder that reads them.
    labels: Vec<u8>,
}

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

#[pymethods]
impl Sim {
    /// `config`: a LatentDrive configuration as TOML text (unknown keys and bad values are
    /// errors); `num_envs` environments, each reset with seed 0; `encoder`: a model folder
    /// whose encoder makes the 64-float latents (none: no latents).
    #[new]
    #[pyo3(signature = (config, num_envs = 1, encoder = None))]
    fn new(config: &str, num_envs: usize, encoder: Option<&str>) -> PyResult<Sim> {
        if !(1..=256).contains(&num_envs) {
            return Err(value_error(format!(
                "num_envs must be 1 to 256, not {num_envs}"
            )));
        }
        let config = Config::from_toml(config).map_err(value_error)?;
        let encoder = match encoder {
            Some(dir) => Some(
                LatentEncoder::load(Path::new(dir))
                    .map_err(|e| value_error(format!("cannot load the encoder in {dir}: {e}")))?,
            ),
            None => None,
        };
        let gpu = Gpu::new().map_err(|e| PyRuntimeError::new_err(format!("no renderer: {e}")))?;
        let scenarios: Vec<Scenario> = (0..num_envs)
            .map(|_| Scenario::from_config(&config.sim, 0))
            .collect();
        let env = VecEnv::new(config.sim.clone(), &scenarios, Some(gpu))
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok(Sim {
            env,
            config,
            encoder,
            latents: Vec::new(),
            labels: Vec::new(),
        })
    }

    /// Starts a new episode in environment `env` on the track built from `seed` (in the
    /// configured weather, or the one the seed draws from `sim.weathers`).
    fn reset(&mut self, env: usize, seed: u64) -> PyResult<()> {
        self.check_env(env)?;
        let scenario = Scenario::from_config(&self.config.sim, seed);
        self.env
            .reset(&[(env, scenario)])
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Steps every environment with its action (an index into `actions`). An environment
    /// whose episode is over must be reset first.
    fn step(&mut self, actions: Vec<usize>) -> PyResult<()> {
        self.env.step(&actions).map(|_| ()).map_err(value_error)
    }

    /// The camera image of `env`: 128×128×3 bytes, rows top to bottom.
    fn rgb<'py>(&self, py: Python<'py>, env: usize) -> PyResult<Bound<'py, PyBytes>> {
        self.check_env(env)?;
        Ok(PyBytes::new(py, self.env.rgb(env)))
    }

    /// The label image of `env`: 128×128 class ids.
    fn labels<'py>(&self, py: Python<'py>, env: usize) -> PyResult<Bound<'py, PyBytes>> {
        self.check_env(env)?;
        Ok(PyBytes::new(py, self.env.labels(env)))
    }

    /// The latents of every environment's image: `num_envs × 64` floats, row-major, as
    /// little-endian float32 bytes. Needs an encoder.
    fn latents<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let Some(encoder) = &self.encoder else {
            return Err(value_error("this Sim was made without an encoder"));
        };
        // The camera, or the label images for the label autoencoder's encoder.
        let frames = env_frames(encoder.reads_labels(), &self.env, &mut self.labels);
        encoder.encode_into(frames, self.env.len(), &mut self.latents);
        let bytes: Vec<u8> = self.latents.iter().flat_map(|x| x.to_le_bytes()).collect();
        Ok(PyBytes::new(py, &bytes))
    }

    /// The last report of `env`: reward, the episode's end, `l`, `r`, own-lane, track, weather…
    fn info<'py>(&self, py: Python<'py>, env: usize) -> PyResult<Bound<'py, PyDict>> {
        self.check_env(env)?;
        let i: &StepInfo = &self.env.infos()[env];
        let scenario = self.env.episode(env).scenario;
        let d = PyDict::new(py);
        d.set_item("step", i.step)?;
        d.set_item("reward", i.reward)?;
        d.set_item("terminated", i.terminated)?;
        d.set_item("truncated", i.truncated)?;
        d.set_item("crashed", i.crashed)?;
        d.set_item("l", i.l)?;
        d.set_item("r", i.r)?;
        d.set_item("own_lane", i.l == 0.0 && i.r == 0.0)?;
        d.set_item("steer", i.steer)?;
        d.set_item("distance", i.distance)?;
        d.set_item("speed", i.speed)?;
        d.set_item("lateral_offset", i.lateral_offset)?;
        d.set_item("track", scenario.track.name())?;
        d.set_item("weather", scenario.weather.name())?;
        d.set_item("seed", scenario.seed)?;
        Ok(d)
    }

    /// The steering values of the action set (normalized, −1 to 1).
    #[getter]
    fn actions(&self) -> Vec<f32> {
        self.config.sim.actions.clone()
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.env.len()
    }

    #[getter]
    fn max_episode_steps(&self) -> u32 {
        self.config.sim.max_episode_steps
    }

    /// The configuration as TOML (every key, the defaults filled in).
    #[getter]
    fn config(&self) -> String {
        self.config.to_toml()
    }
}

impl Sim {
    fn check_env(&self, env: usize) -> PyResult<()> {
        if env >= self.env.len() {
            return Err(PyIndexError::new_err(format!(
                "env {env} out of range: this Sim has {} environments",
                self.env.len()
            )));
        }
        Ok(())
    }
}

/// The Q-values the Rust policy of the folder `policy` gives `latents` (little-endian float32
/// bytes, `batch × 64`, with the previous action one-hot after each latent for a network that
/// sees it): `batch × actions` floats, row-major, as little-endian float32 bytes.
/// The reference that the package's PyTorch loader is tested against.
#[pyfunction]
fn q_values<'py>(py: Python<'py>, policy: &str, latents: &[u8]) -> PyResult<Bound<'py, PyBytes>> {
    let saved = folder::load(Path::new(policy), &Config::default()).map_err(value_error)?;
    // 64 floats a row, or 64 + actions for a network that also sees the previous action.
    let width = saved.policy.shape().input_width();
    let row = 4 * width;
    if latents.is_empty() || !latents.len().is_multiple_of(row) {
        return Err(value_error(format!(
            "latents must be a whole number of rows of {width} float32, not {} bytes",
            latents.len()
        )));
    }
    let x: Vec<f32> = latents
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let q = saved.policy.q_values(&x, latents.len() / row);
    let bytes: Vec<u8> = q.iter().flat_map(|v| v.to_le_bytes()).collect();
    Ok(PyBytes::new(py, &bytes))
}

/// The track families and weather presets, by their configuration names.
#[pyfunction]
fn tracks() -> Vec<&'static str> {
    latentdrive_common::config::TrackKind::ALL
        .iter()
        .map(|t| t.name())
        .collect()
}

#[pyfunction]
fn weathers() -> Vec<&'static str> {
    latentdrive_common::config::Weather::ALL
        .iter()
        .map(|w| w.name())
        .collect()
}

#[pymodule]
fn _latentdrive(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    // The repository this module was built from: where the shipped models are.
    m.add("REPOSITORY", concat!(env!("CARGO_MANIFEST_DIR"), "/.."))?;
    // `latentdrive eval`'s first evaluation seed (`eval.seed`'s default).
    m.add(
        "EVAL_SEED",
        latentdrive_common::config::EvalConfig::default().seed,
    )?;
    m.add_function(wrap_pyfunction!(tracks, m)?)?;
    m.add_function(wrap_pyfunction!(weathers, m)?)?;
    m.add_function(wrap_pyfunction!(q_values, m)?)?;
    Ok(())
}
