//! LatentDrive's driving world.
//!
//! - [`track`]: roads, rails and props generated from a seed.
//! - [`physics`]: the car in rapier, a kinematic bicycle with a speed controller.
//! - [`geometry`], [`reward`]: `l`, `r`, the paper's reward and episode end.
//! - [`episode`]: the pure step, a function of explicit state with a fixed `dt`.
//! - [`outcome`]: how a failed episode ended (a crash, swinging, the inside or outside of a
//!   bend).
//! - [`mesh`], [`render`], [`weather`]: the headless wgpu camera (RGB and labels in one pass).
//! - [`env`]: Gymnasium-style single and vectorised environments.

pub mod env;
pub mod episode;
pub mod geometry;
pub mod mesh;
pub mod outcome;
pub mod physics;
pub mod render;
pub mod reward;
pub mod tools;
pub mod track;
pub mod weather;

pub use env::{Env, Observation, SimError, Step, VecEnv};
pub use episode::{Episode, Scenario, StepInfo};
pub use render::{Gpu, IMAGE_SIZE, LABEL_BYTES, RGB_BYTES};
