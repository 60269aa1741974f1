//! Gymnasium-style environments: [`VecEnv`] steps N episodes and renders all their cameras in
//! one submission; [`Env`] is the single-environment form with owned observations.

use crate::episode::{Episode, Scenario, StepInfo};
use crate::mesh::Mesh;
use crate::render::{Gpu, GpuMesh, LABEL_BYTES, RGB_BYTES, RenderError, Renderer, View};
use crate::weather::WeatherParams;
use latentdrive_common::config::SimConfig;
use std::sync::Arc;

/// Environment failures.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error("env {env}: action {action} is out of range (the action set has {n} actions)")]
    BadAction { env: usize, action: usize, n: usize },
    #[error("env {env}: the episode is over; reset it before stepping")]
    EpisodeOver { env: usize },
    #[error("{got} actions given for {want} environments")]
    WrongActionCount { got: usize, want: usize },
    #[error("env index {0} is out of range")]
    NoSuchEnv(usize),
}

/// N environments sharing one renderer (or none: physics only).
pub struct VecEnv {
    cfg: SimConfig,
    episodes: Vec<Episode>,
    meshes: Vec<Option<GpuMesh>>,
    renderer: Option<Renderer>,
    rgb: Vec<u8>,
    labels: Vec<u8>,
    infos: Vec<StepInfo>,
}

impl VecEnv {
    /// One environment per scenario, each reset to its scenario. With `gpu` the cameras render
    /// (and every step returns images); without, only physics runs.
    pub fn new(
        cfg: SimConfig,
        scenarios: &[Scenario],
        gpu: Option<Arc<Gpu>>,
    ) -> Result<VecEnv, SimError> {
        let n = scenarios.len();
        let episodes: Vec<Episode> = scenarios.iter().map(|s| Episode::new(&cfg, *s)).collect();
        let infos = episodes.iter().map(|e| *e.info()).collect();
        let renderer = gpu.map(|g| Renderer::new(g, n));
        let frame_envs = if renderer.is_some() { n } else { 0 };
        let mut env = VecEnv {
            meshes: (0..n).map(|_| None).collect(),
            episodes,
            renderer,
            rgb: vec![0; frame_envs * RGB_BYTES],
            labels: vec![0; frame_envs * LABEL_BYTES],
            infos,
            cfg,
        };
        for i in 0..n {
            env.upload(i);
        }
        env.render((0..n).collect::<Vec<_>>().as_slice())?;
        Ok(env)
    }

    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Whether cameras render.
    pub fn renders(&self) -> bool {
        self.renderer.is_some()
    }

    /// The device's adapter name, if rendering.
    pub fn adapter(&self) -> Option<String> {
        self.renderer.as_ref().map(|r| r.gpu().adapter_name())
    }

    /// Triangles drawn by the last frame (all environments).
    pub fn last_triangles(&self) -> u64 {
        self.renderer.as_ref().map_or(0, |r| r.last_triangles)
    }

    fn upload(&mut self, i: usize) {
        if let Some(r) = &self.renderer {
            let mesh = Mesh::build(&self.episodes[i].track);
            self.meshes[i] = Some(GpuMesh::upload(r.gpu(), &mesh));
        }
    }

    fn render(&mut self, envs: &[usize]) -> Result<(), SimError> {
        let Some(renderer) = self.renderer.as_mut() else {
            return Ok(());
        };
        let views: Vec<View<'_>> = envs
            .iter()
            .map(|&i| {
                let e = &self.episodes[i];
                View {
                    mesh: self.meshes[i]
                        .as_ref()
                        .expect("meshes exist while rendering"),
                    camera: e.camera(),
                    weather: WeatherParams::preset(e.scenario.weather),
                    dashed_centre: e.track.dashed_centre,
                }
            })
            .collect();
        renderer.render(&views)?;
        for (k, &i) in envs.iter().enumerate() {
            self.rgb[i * RGB_BYTES..(i + 1) * RGB_BYTES].copy_from_slice(renderer.rgb(k));
            self.labels[i * LABEL_BYTES..(i + 1) * LABEL_BYTES].copy_from_slice(renderer.labels(k));
        }
        Ok(())
    }

    /// Steps every environment with its action (an index into the configured action set),
    /// then renders all cameras. Environments whose episode is over must be reset first.
    pub fn step(&mut self, actions: &[usize]) -> Result<&[StepInfo], SimError> {
        if actions.len() != self.len() {
            return Err(SimError::WrongActionCount {
                got: actions.len(),
                want: self.len(),
            });
        }
        let n_actions = self.cfg.actions.len();
        for (env, (&action, e)) in actions.iter().zip(&self.episodes).enumerate() {
            if action >= n_actions {
                return Err(SimError::BadAction {
                    env,
                    action,
                    n: n_actions,
                });
            }
            if e.done() {
                return Err(SimError::EpisodeOver { env });
            }
        }
        for (i, (&action, e)) in actions.iter().zip(self.episodes.iter_mut()).enumerate() {
            self.infos[i] = e.step(&self.cfg, action);
        }
        let all: Vec<usize> = (0..self.len()).collect();
        self.render(&all)?;
        Ok(&self.infos)
    }

    /// Resets the given environments to new scenarios (one rendered frame for all of them).
    pub fn reset(&mut self, resets: &[(usize, Scenario)]) -> Result<(), SimError> {
        let episodes = resets
            .iter()
            .map(|&(i, scenario)| (i, Episode::new(&self.cfg, scenario)))
            .collect();
        self.reset_episodes(episodes)
    }

    /// Replaces the given environments' episodes with ones the caller built (for example with
    /// [`Episode::on_track`], to start mid-track), one rendered frame for all of them.
    pub fn reset_episodes(&mut self, resets: Vec<(usize, Episode)>) -> Result<(), SimError> {
        let mut envs = Vec::with_capacity(resets.len());
        for (i, episode) in resets {
            if i >= self.len() {
                return Err(SimError::NoSuchEnv(i));
            }
            self.infos[i] = *episode.info();
            self.episodes[i] = episode;
            self.upload(i);
            envs.push(i);
        }
        self.render(&envs)
    }

    /// Latest report of every environment.
    pub fn infos(&self) -> &[StepInfo] {
        &self.infos
    }

    pub fn episode(&self, i: usize) -> &Episode {
        &self.episodes[i]
    }

    /// Latest RGB image of environment `i` (128×128×3), empty without rendering.
    pub fn rgb(&self, i: usize) -> &[u8] {
        self.rgb
            .get(i * RGB_BYTES..(i + 1) * RGB_BYTES)
            .unwrap_or(&[])
    }

    /// Latest label image of environment `i` (128×128 class ids), empty without rendering.
    pub fn labels(&self, i: usize) -> &[u8] {
        self.labels
            .get(i * LABEL_BYTES..(i + 1) * LABEL_BYTES)
            .unwrap_or(&[])
    }

    /// All environments' RGB images, environment-major (N×128×128×3).
    pub fn rgb_batch(&self) -> &[u8] {
        &self.rgb
    }
}

/// What the camera sees, and the state report, at one instant.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// 128×128×3 RGB, rows top to bottom.
    pub rgb: Vec<u8>,
    /// 128×128 class ids.
    pub labels: Vec<u8>,
    pub info: StepInfo,
}

/// The result of one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub observation: Observation,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
}

/// A single environment, in the spirit of Gymnasium's `Env`.
pub struct Env {
    inner: VecEnv,
    scenario: Scenario,
}

impl Env {
    /// An environment of `cfg`'s track and weather, reset with seed 0.
    pub fn new(cfg: SimConfig, gpu: Option<Arc<Gpu>>) -> Result<Env, SimError> {
        let scenario = Scenario::from_config(&cfg, 0);
        Ok(Env {
            inner: VecEnv::new(cfg, &[scenario], gpu)?,
            scenario,
        })
    }

    fn observation(&self) -> Observation {
        Observation {
            rgb: self.inner.rgb(0).to_vec(),
            labels: self.inner.labels(0).to_vec(),
            info: self.inner.infos()[0],
        }
    }

    /// Starts a new episode on the track built from `seed`.
    pub fn reset(&mut self, seed: u64) -> Result<Observation, SimError> {
        self.scenario.seed = seed;
        self.inner.reset(&[(0, self.scenario)])?;
        Ok(self.observation())
    }

    /// Starts a new episode in `scenario`.
    pub fn reset_to(&mut self, scenario: Scenario) -> Result<Observation, SimError> {
        self.scenario = scenario;
        self.inner.reset(&[(0, scenario)])?;
        Ok(self.observation())
    }

    pub fn step(&mut self, action: usize) -> Result<Step, SimError> {
        let info = self.inner.step(&[action])?[0];
        Ok(Step {
            observation: self.observation(),
            reward: info.reward,
            terminated: info.terminated,
            truncated: info.truncated,
        })
    }

    pub fn episode(&self) -> &Episode {
        self.inner.episode(0)
    }
}
