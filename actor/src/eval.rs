//! Greedy evaluation: success rate (500 steps without crashing or leaving the road), the
//! fraction of steps wholly in the own lane, mean |Δsteer| per step, mean return; optionally
//! recorded to MCAP (RGB, labels, and per step the steering, reward and pose) for Foxglove.

use crate::service::is_success;
use latentdrive_common::config::{Config, TrackKind, Weather};
use latentdrive_common::transition::LATENT_DIM;
use latentdrive_learner::qnet::QPolicy;
use latentdrive_perception::LatentEncoder;
use latentdrive_perception::dataset::{DatasetError, DatasetWriter};
use latentdrive_sim::{Gpu, Scenario, SimError, VecEnv};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Record(#[from] DatasetError),
}

/// `latentdrive eval`'s JSON.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalReport {
    pub episodes: usize,
    pub success_rate: f64,
    pub own_lane_fraction: f64,
    pub mean_abs_dsteer: f64,
    pub mean_return: f64,
    pub crash_rate: f64,
    pub mean_length: f64,
    pub track: String,
    pub weather: String,
}

const STEP_SCHEMA: &str = r#"{"type":"object","properties":{"episode":{"type":"integer"},"step":{"type":"integer"},"steer":{"type":"number"},"reward":{"type":"number"},"l":{"type":"number"},"r":{"type":"number"},"x":{"type":"number"},"y":{"type":"number"},"yaw":{"type":"number"},"crashed":{"type":"boolean"}}}"#;

#[derive(Serialize)]
struct StepRecord {
    episode: usize,
    seed: u64,
    step: u32,
    steer: f32,
    reward: f32,
    l: f32,
    r: f32,
    x: f32,
    y: f32,
    yaw: f32,
    crashed: bool,
}

#[derive(Default)]
struct Tally {
    steps: u32,
    in_lane: u32,
    dsteer: f64,
    last_steer: f32,
    ret: f64,
}

/// Runs `episodes` greedy episodes on `track` in `weather`, `cfg.eval.envs` at a time, with
/// track seeds `cfg.eval.seed + k`.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    cfg: &Config,
    policy: &QPolicy,
    encoder: &LatentEncoder,
    track: TrackKind,
    weather: Weather,
    episodes: usize,
    record: Option<&Path>,
    gpu: Arc<Gpu>,
    mut progress: impl FnMut(usize),
) -> Result<EvalReport, EvalError> {
    let mut recorder = record
        .map(|p| DatasetWriter::create_with_info(p, "latentdrive.EvalStep", STEP_SCHEMA))
        .transpose()?;
    let wave = cfg.eval.envs.clamp(1, episodes.max(1));
    let scenario = |k: usize| Scenario {
        track,
        weather,
        seed: cfg.eval.seed + k as u64,
    };
    let (mut successes, mut crashes, mut lane, mut dsteer, mut ret, mut length) =
        (0usize, 0usize, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut done_episodes = 0usize;
    let mut env: Option<VecEnv> = None;
    let mut start = 0;
    while start < episodes {
        let n = wave.min(episodes - start);
        let scenarios: Vec<Scenario> = (start..start + n).map(scenario).collect();
        let e = match env.as_mut() {
            Some(e) if e.len() == n => {
                e.reset(&scenarios.iter().copied().enumerate().collect::<Vec<_>>())?;
                e
            }
            _ => env.insert(VecEnv::new(cfg.sim.clone(), &scenarios, Some(gpu.clone()))?),
        };
        let mut tallies: Vec<Tally> = (0..n).map(|_| Tally::default()).collect();
        let mut active = vec![true; n];
        while active.iter().any(|a| *a) {
            let latents = encoder.encode(e.rgb_batch(), n);
            debug_assert_eq!(latents.len(), n * LATENT_DIM);
            let actions = policy.greedy(&latents, n);
            // Finished episodes are parked on a fresh copy of their scenario (ignored).
            let parked: Vec<(usize, Scenario)> = (0..n)
                .filter(|&i| !active[i] && e.infos()[i].done())
                .map(|i| (i, scenarios[i]))
                .collect();
            if !parked.is_empty() {
                e.reset(&parked)?;
            }
            let infos = e.step(&actions)?.to_vec();
            for i in 0..n {
                if !active[i] {
                    continue;
                }
                let info = &infos[i];
                let t = &mut tallies[i];
                if t.steps > 0 {
                    t.dsteer += (info.steer - t.last_steer).abs() as f64;
                }
                t.last_steer = info.steer;
                t.steps += 1;
                t.ret += info.reward as f64;
                if info.l == 0.0 && info.r == 0.0 {
                    t.in_lane += 1;
                }
                if let Some(rec) = recorder.as_mut() {
                    let step = StepRecord {
                        episode: start + i,
                        seed: scenarios[i].seed,
                        step: info.step,
                        steer: info.steer,
                        reward: info.reward,
                        l: info.l,
                        r: info.r,
                        x: info.pose.x,
                        y: info.pose.y,
                        yaw: info.pose.yaw,
                        crashed: info.crashed,
                    };
                    let json = serde_json::to_vec(&step).unwrap_or_default();
                    rec.write_json(&json, e.rgb(i), e.labels(i))?;
                }
                if info.done() {
                    active[i] = false;
                    done_episodes += 1;
                    progress(done_episodes);
                    successes += is_success(info, &cfg.sim) as usize;
                    crashes += info.crashed as usize;
                    lane += t.in_lane as f64 / t.steps as f64;
                    dsteer += t.dsteer / (t.steps.max(2) - 1) as f64;
                    ret += t.ret;
                    length += t.steps as f64;
                }
            }
        }
        start += n;
    }
    if let Some(rec) = recorder {
        rec.close()?;
    }
    let k = episodes.max(1) as f64;
    Ok(EvalReport {
        episodes,
        success_rate: successes as f64 / k,
        own_lane_fraction: lane / k,
        mean_abs_dsteer: dsteer / k,
        mean_return: ret / k,
        crash_rate: crashes as f64 / k,
        mean_length: length / k,
        track: track.to_string(),
        weather: weather.to_string(),
    })
}

/// One frame of a greedy drive, for picture strips.
#[derive(Clone, Debug)]
pub struct Snapshot {
    pub step: u32,
    /// The steering chosen at this frame (the action taken from it).
    pub steer: f32,
    pub rgb: Vec<u8>,
    pub labels: Vec<u8>,
}

/// Drives one greedy episode on track seed `seed` (the same episode [`evaluate`] drives for
/// that seed) and keeps every `every`-th frame with the steering chosen there, until the
/// episode ends. Also returns the episode's last step report.
#[allow(clippy::too_many_arguments)]
pub fn drive_snapshots(
    cfg: &Config,
    policy: &QPolicy,
    encoder: &LatentEncoder,
    track: TrackKind,
    weather: Weather,
    seed: u64,
    every: u32,
    gpu: Arc<Gpu>,
) -> Result<(Vec<Snapshot>, latentdrive_sim::StepInfo), EvalError> {
    let scenario = Scenario {
        track,
        weather,
        seed,
    };
    let mut env = VecEnv::new(cfg.sim.clone(), &[scenario], Some(gpu))?;
    let mut shots = Vec::new();
    let every = every.max(1);
    loop {
        let latent = encoder.encode(env.rgb_batch(), 1);
        let action = policy.greedy(&latent, 1)[0];
        let step = env.infos()[0].step;
        if step % every == 0 {
            shots.push(Snapshot {
                step,
                steer: cfg.sim.actions[action],
                rgb: env.rgb(0).to_vec(),
                labels: env.labels(0).to_vec(),
            });
        }
        let info = env.step(&[action])?[0];
        if info.done() {
            return Ok((shots, info));
        }
    }
}
