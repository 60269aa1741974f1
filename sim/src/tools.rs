//! What the `latentdrive sim` commands do: render a drive to PNG files, measure speed, and a
//! pure-pursuit driver that shows the world can be driven.

use crate::env::{SimError, VecEnv};
use crate::episode::{Episode, Scenario};
use crate::render::{Gpu, IMAGE_SIZE};
use crate::track::START_S;
use latentdrive_common::classes::colorize;
use latentdrive_common::config::SimConfig;
use latentdrive_common::image::{ImageError, write_rgb_png};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Tool failures.
#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("cannot create {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// The index of the action closest to straight ahead.
pub fn straight_action(cfg: &SimConfig) -> usize {
    cfg.actions
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
        .map_or(0, |(i, _)| i)
}

/// A pure-pursuit driver: steers towards the point of its own lane `lookahead` metres ahead and
/// picks the action closest to that steering. A reference, not a learner.
pub fn pursuit_action(episode: &Episode, cfg: &SimConfig, lookahead: f32) -> usize {
    let info = episode.info();
    let track = &episode.track;
    let pose = info.pose;
    let s = info.distance + START_S;
    let target = track.world(s + lookahead, crate::episode::OWN_LANE_D);
    let dx = target.x - pose.x;
    let dy = target.y - pose.y;
    // Target in the car's frame; positive `y` is to the left.
    let y = -pose.yaw.sin() * dx + pose.yaw.cos() * dy;
    let dist2 = dx * dx + dy * dy;
    let curvature = 2.0 * y / dist2.max(1e-3);
    let wheel = (curvature * 2.7).atan();
    let steer = -wheel / cfg.max_steer_deg.to_radians();
    cfg.actions
        .iter()
        .enumerate()
        .min_by(|a, b| (a.1 - steer).abs().total_cmp(&(b.1 - steer).abs()))
        .map_or(0, |(i, _)| i)
}

fn create_dir(dir: &Path) -> Result<(), ToolError> {
    std::fs::create_dir_all(dir).map_err(|source| ToolError::Io {
        path: dir.display().to_string(),
        source,
    })
}

/// Writes `rgb_NNN.png` and `labels_NNN.png` (colour-coded) of frame `k` of env `i`.
pub fn write_frame(
    env: &VecEnv,
    i: usize,
    dir: &Path,
    k: usize,
) -> Result<[PathBuf; 2], ToolError> {
    let rgb = dir.join(format!("rgb_{k:03}.png"));
    let labels = dir.join(format!("labels_{k:03}.png"));
    write_rgb_png(&rgb, IMAGE_SIZE, IMAGE_SIZE, env.rgb(i))?;
    write_rgb_png(&labels, IMAGE_SIZE, IMAGE_SIZE, &colorize(env.labels(i)))?;
    Ok([rgb, labels])
}

/// Drives `scenario` straight ahead for `frames` frames (the first is the reset's), writing
/// each frame's RGB and label images into `out`. Stops early if the episode ends.
pub fn render_drive(
    cfg: &SimConfig,
    scenario: Scenario,
    frames: usize,
    out: &Path,
    gpu: Arc<Gpu>,
    mut progress: impl FnMut(usize),
) -> Result<Vec<PathBuf>, ToolError> {
    create_dir(out)?;
    let mut env = VecEnv::new(cfg.clone(), &[scenario], Some(gpu))?;
    let straight = straight_action(cfg);
    let mut written = Vec::new();
    for k in 0..frames {
        if k > 0 {
            if env.infos()[0].done() {
                break;
            }
            env.step(&[straight])?;
        }
        written.extend(write_frame(&env, 0, out, k)?);
        progress(k + 1);
    }
    Ok(written)
}

/// `latentdrive sim bench`'s report.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// Environment steps per second with cameras rendering, all environments together.
    pub steps_per_sec: f64,
    /// Environment steps per second with rendering off.
    pub physics_steps_per_sec: f64,
    pub envs: usize,
    /// Vector steps timed (each steps every environment).
    pub steps: usize,
    pub adapter: String,
    /// Mean triangles drawn per camera frame.
    pub triangles_per_view: f64,
    pub track: String,
}

fn timed_run(
    env: &mut VecEnv,
    steps: usize,
    mut progress: impl FnMut(usize),
) -> Result<(f64, f64), SimError> {
    let n = env.len();
    let mut actions = vec![0usize; n];
    let n_actions = env.config().actions.len();
    let mut triangles = 0u64;
    let mut next_seed = 1_000u64;
    let start = Instant::now();
    for t in 0..steps {
        let resets: Vec<(usize, Scenario)> = env
            .infos()
            .iter()
            .enumerate()
            .filter(|(_, info)| info.done())
            .map(|(i, _)| {
                next_seed += 1;
                (
                    i,
                    Scenario {
                        seed: next_seed,
                        ..env.episode(i).scenario
                    },
                )
            })
            .collect();
        if !resets.is_empty() {
            env.reset(&resets)?;
        }
        for (i, a) in actions.iter_mut().enumerate() {
            // A fixed pseudo-random steering pattern, held for a few steps.
            *a = (((t / 5 + i * 7).wrapping_mul(2_654_435_761)) >> 7) % n_actions;
        }
        env.step(&actions)?;
        triangles += env.last_triangles();
        progress(t + 1);
    }
    let secs = start.elapsed().as_secs_f64();
    Ok((
        (steps * n) as f64 / secs,
        triangles as f64 / (steps * n) as f64,
    ))
}

/// Measures rendered and physics-only step rates over `steps` vector steps of `envs`
/// environments on the configured track.
pub fn bench(
    cfg: &SimConfig,
    envs: usize,
    steps: usize,
    gpu: Arc<Gpu>,
    mut progress: impl FnMut(usize),
) -> Result<BenchReport, ToolError> {
    let scenarios: Vec<Scenario> = (0..envs as u64)
        .map(|s| Scenario::from_config(cfg, s))
        .collect();
    let adapter = gpu.adapter_name();
    let mut physics = VecEnv::new(cfg.clone(), &scenarios, None)?;
    // Physics is ~100× cheaper: time it over proportionally more steps.
    let (physics_rate, _) = timed_run(&mut physics, steps * 10, |_| {})?;
    let mut rendered = VecEnv::new(cfg.clone(), &scenarios, Some(gpu))?;
    // Warm up (shader compilation, first allocations) outside the timing.
    timed_run(&mut rendered, 10, |_| {})?;
    let (rate, triangles) = timed_run(&mut rendered, steps, &mut progress)?;
    Ok(BenchReport {
        steps_per_sec: rate,
        physics_steps_per_sec: physics_rate,
        envs,
        steps,
        adapter,
        triangles_per_view: triangles,
        track: cfg.track.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::config::{TrackKind, Weather};

    #[test]
    fn the_reference_driver_completes_every_track_with_three_actions() {
        // The task is solvable with the paper's action set: a pure-pursuit driver restricted to
        // {-0.4, 0, 0.4} survives 500 steps on every track kind, left turn included.
        let cfg = SimConfig::default();
        for track in TrackKind::ALL {
            for seed in 0..4 {
                let mut e = Episode::new(
                    &cfg,
                    Scenario {
                        track,
                        weather: Weather::Clear,
                        seed,
                    },
                );
                let mut in_lane = 0;
                while !e.done() {
                    let info = e.step(&cfg, pursuit_action(&e, &cfg, 5.0));
                    if info.l == 0.0 && info.r == 0.0 {
                        in_lane += 1;
                    }
                }
                let info = e.info();
                assert!(
                    info.truncated && !info.crashed,
                    "{track} seed {seed}: {info:?}"
                );
                assert_eq!(info.step, 500);
                assert!(
                    in_lane > 450,
                    "{track} seed {seed}: {in_lane} steps in lane"
                );
            }
        }
    }

    #[test]
    fn straight_action_is_the_zero_one() {
        let mut cfg = SimConfig::default();
        assert_eq!(straight_action(&cfg), 1);
        cfg.actions = SimConfig::evenly_spaced_actions(7, 0.6);
        assert_eq!(straight_action(&cfg), 3);
    }
}
