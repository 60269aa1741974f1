//! Greedy evaluation: success rate (500 steps without crashing or leaving the road), the
//! fraction of steps wholly in the own lane, mean |Δsteer| per step, mean return; optionally
//! recorded to MCAP (RGB, labels, and per step the steering, reward and pose) for Foxglove.

use crate::agent::{EpisodeTally, is_success};
use latentdrive_common::config::{Config, TrackKind, Weather};
use latentdrive_common::transition::LATENT_DIM;
use latentdrive_perception::LatentEncoder;
use latentdrive_perception::dataset::{DatasetError, DatasetWriter};
use latentdrive_policy::QPolicy;
use latentdrive_sim::{Gpu, Scenario, SimError, StepInfo, VecEnv};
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

/// What a policy, an encoder and a world an evaluation drives in.
pub struct Evaluation<'a> {
    pub cfg: &'a Config,
    pub policy: &'a QPolicy,
    pub encoder: &'a LatentEncoder,
    pub track: TrackKind,
    pub weather: Weather,
    pub gpu: Arc<Gpu>,
}

/// Sums over finished episodes.
#[derive(Default)]
struct Totals {
    episodes: usize,
    successes: usize,
    crashes: usize,
    lane: f64,
    dsteer: f64,
    ret: f64,
    length: f64,
}

impl Totals {
    fn add(&mut self, tally: &EpisodeTally, last: &StepInfo, cfg: &Config) {
        self.episodes += 1;
        self.successes += is_success(last, &cfg.sim) as usize;
        self.crashes += last.crashed as usize;
        self.lane += tally.own_lane_fraction();
        self.dsteer += tally.mean_abs_dsteer();
        self.ret += tally.ret;
        self.length += tally.steps as f64;
    }

    fn report(&self, episodes: usize, track: TrackKind, weather: Weather) -> EvalReport {
        let k = episodes.max(1) as f64;
        EvalReport {
            episodes,
            success_rate: self.successes as f64 / k,
            own_lane_fraction: self.lane / k,
            mean_abs_dsteer: self.dsteer / k,
            mean_return: self.ret / k,
            crash_rate: self.crashes as f64 / k,
            mean_length: self.length / k,
            track: track.to_string(),
            weather: weather.to_string(),
        }
    }
}

/// The step budget of an evaluation: `episodes × sim.max_episode_steps` (what
/// [`evaluate`]'s progress counts up to).
pub fn step_budget(cfg: &Config, episodes: usize) -> u64 {
    episodes as u64 * cfg.sim.max_episode_steps as u64
}

/// Runs `episodes` greedy episodes, `cfg.eval.envs` at a time, with track seeds
/// `cfg.eval.seed + k`. After every step `progress` hears how much of the [`step_budget`] is
/// done (an episode that ends early counts its remaining steps as done).
pub fn evaluate(
    e: &Evaluation<'_>,
    episodes: usize,
    record: Option<&Path>,
    mut progress: impl FnMut(u64),
) -> Result<EvalReport, EvalError> {
    let mut recorder = record
        .map(|p| DatasetWriter::create_with_info(p, "latentdrive.EvalStep", STEP_SCHEMA))
        .transpose()?;
    let wave = e.cfg.eval.envs.clamp(1, episodes.max(1));
    let mut totals = Totals::default();
    let limit = e.cfg.sim.max_episode_steps as u64;
    let done = std::cell::Cell::new(0u64);
    let mut env: Option<VecEnv> = None;
    let mut start = 0;
    while start < episodes {
        let n = wave.min(episodes - start);
        let scenarios: Vec<Scenario> = (start..start + n)
            .map(|k| Scenario {
                track: e.track,
                weather: e.weather,
                seed: e.cfg.eval.seed + k as u64,
            })
            .collect();
        let venv = match env.as_mut() {
            Some(v) if v.len() == n => {
                v.reset(&scenarios.iter().copied().enumerate().collect::<Vec<_>>())?;
                v
            }
            _ => env.insert(VecEnv::new(
                e.cfg.sim.clone(),
                &scenarios,
                Some(e.gpu.clone()),
            )?),
        };
        let wave = Wave {
            env: venv,
            scenarios: &scenarios,
            first_episode: start,
        };
        drive_wave(
            e,
            wave,
            recorder.as_mut(),
            |tally, last| {
                totals.add(tally, last, e.cfg);
                done.set(done.get() + limit.saturating_sub(tally.steps as u64));
            },
            |steps| {
                done.set(done.get() + steps);
                progress(done.get());
            },
        )?;
        start += n;
    }
    if let Some(rec) = recorder {
        rec.close()?;
    }
    Ok(totals.report(episodes, e.track, e.weather))
}

/// One wave of episodes: one per env of `env`, already reset to `scenarios`, numbered from
/// `first_episode`.
struct Wave<'a> {
    env: &'a mut VecEnv,
    scenarios: &'a [Scenario],
    first_episode: usize,
}

/// Drives a wave to the ends of its episodes; `finished` hears each episode's tally and last
/// step, `stepped` how many episodes took a step, after each step.
fn drive_wave(
    e: &Evaluation<'_>,
    wave: Wave<'_>,
    mut recorder: Option<&mut DatasetWriter>,
    mut finished: impl FnMut(&EpisodeTally, &StepInfo),
    mut stepped: impl FnMut(u64),
) -> Result<(), EvalError> {
    let Wave {
        env,
        scenarios,
        first_episode,
    } = wave;
    let n = scenarios.len();
    let mut tallies = vec![EpisodeTally::default(); n];
    let mut active = vec![true; n];
    let (mut latents, mut actions) = (Vec::new(), Vec::new());
    while active.iter().any(|a| *a) {
        e.encoder.encode_into(env.rgb_batch(), n, &mut latents);
        debug_assert_eq!(latents.len(), n * LATENT_DIM);
        e.policy.greedy_into(&latents, n, &mut actions);
        // Finished episodes are parked on a fresh copy of their scenario (ignored).
        let parked: Vec<(usize, Scenario)> = (0..n)
            .filter(|&i| !active[i] && env.infos()[i].done())
            .map(|i| (i, scenarios[i]))
            .collect();
        if !parked.is_empty() {
            env.reset(&parked)?;
        }
        let infos = env.step(&actions)?.to_vec();
        stepped(active.iter().filter(|a| **a).count() as u64);
        for (i, info) in infos.iter().enumerate() {
            if !active[i] {
                continue;
            }
            tallies[i].add(info);
            if let Some(rec) = recorder.as_deref_mut() {
                record_step(rec, first_episode + i, scenarios[i].seed, info, env, i)?;
            }
            if info.done() {
                active[i] = false;
                finished(&tallies[i], info);
            }
        }
    }
    Ok(())
}

fn record_step(
    rec: &mut DatasetWriter,
    episode: usize,
    seed: u64,
    info: &StepInfo,
    env: &VecEnv,
    i: usize,
) -> Result<(), EvalError> {
    let step = StepRecord {
        episode,
        seed,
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
    rec.write_json(&json, env.rgb(i), env.labels(i))?;
    Ok(())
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
pub fn drive_snapshots(
    e: &Evaluation<'_>,
    seed: u64,
    every: u32,
) -> Result<(Vec<Snapshot>, StepInfo), EvalError> {
    let (cfg, policy, encoder) = (e.cfg, e.policy, e.encoder);
    let scenario = Scenario {
        track: e.track,
        weather: e.weather,
        seed,
    };
    let mut env = VecEnv::new(cfg.sim.clone(), &[scenario], Some(e.gpu.clone()))?;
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
