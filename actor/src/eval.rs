//! Greedy evaluation: success rate (500 steps without crashing or leaving the road), the
//! fraction of steps wholly in the own lane, mean |Δsteer| per step, mean return; optionally
//! recorded to MCAP (RGB, labels, and per step the steering, reward and pose) for Foxglove.

use crate::agent::{EpisodeTally, is_success};
use latentdrive_common::config::{Config, TrackKind, Weather};
use latentdrive_common::transition::LATENT_DIM;
use latentdrive_perception::LatentEncoder;
use latentdrive_perception::dataset::{DatasetError, DatasetWriter};
use latentdrive_perception::encoder::env_frames;
use latentdrive_policy::QPolicy;
use latentdrive_sim::outcome::{self, Failure};
use latentdrive_sim::{Episode, Gpu, Scenario, SimError, StepInfo, VecEnv};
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
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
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
    /// Each episode's outcome in seed order (episode `k` drove track seed `eval.seed + k`):
    /// `1` reached the end of the road, `0` did not. What the shipped policies' regression
    /// check compares episode by episode.
    #[serde(default)]
    pub outcomes: String,
    /// The episodes that did not succeed, by how they ended.
    #[serde(default)]
    pub failures: FailureCounts,
}

/// Failed episodes by how they ended ([`Failure`]; they sum to the episodes that did not
/// succeed).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct FailureCounts {
    /// Hit a rail, a barrier or a roadside prop on the inside of a bend.
    pub crash_inside: usize,
    /// … on the outside of a bend (ran wide into it).
    pub crash_outside: usize,
    /// … where the road runs straight.
    pub crash_straight: usize,
    /// Left the road swinging from side to side.
    pub oscillation: usize,
    /// Left the road on the inside of a bend.
    pub off_inside: usize,
    /// Left the road on the outside of a bend.
    pub off_outside: usize,
    /// Left the road where it runs straight.
    pub off_straight: usize,
    /// Ended before the step limit without crashing or leaving the road.
    pub short: usize,
}

impl FailureCounts {
    /// Counts one failed episode.
    pub fn add(&mut self, failure: Failure) {
        use latentdrive_sim::outcome::Place::{Inside, Outside, Straight};
        *match failure {
            Failure::Crash(Inside) => &mut self.crash_inside,
            Failure::Crash(Outside) => &mut self.crash_outside,
            Failure::Crash(Straight) => &mut self.crash_straight,
            Failure::Oscillation => &mut self.oscillation,
            Failure::OffRoad(Inside) => &mut self.off_inside,
            Failure::OffRoad(Outside) => &mut self.off_outside,
            Failure::OffRoad(Straight) => &mut self.off_straight,
            Failure::Short => &mut self.short,
        } += 1;
    }

    /// Crashes, wherever they were.
    pub fn crashes(&self) -> usize {
        self.crash_inside + self.crash_outside + self.crash_straight
    }

    /// Every failed episode.
    pub fn total(&self) -> usize {
        self.crashes()
            + self.oscillation
            + self.off_inside
            + self.off_outside
            + self.off_straight
            + self.short
    }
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
    crashes: usize,
    lane: f64,
    dsteer: f64,
    ret: f64,
    length: f64,
    /// Success of episode `k` (the episodes of a wave finish in any order).
    outcomes: Vec<Option<bool>>,
    failures: FailureCounts,
}

impl Totals {
    fn add(&mut self, episode: usize, tally: &EpisodeTally, ended: &Episode, cfg: &Config) {
        let last = ended.info();
        let success = is_success(last, &cfg.sim);
        if self.outcomes.len() <= episode {
            self.outcomes.resize(episode + 1, None);
        }
        self.outcomes[episode] = Some(success);
        let max_steps = cfg.sim.max_episode_steps;
        let (curvature, reversals) = (ended.curvature(), tally.reversals.recent());
        if let Some(f) = outcome::failure(last, curvature, reversals, max_steps) {
            self.failures.add(f);
        }
        self.episodes += 1;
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
            success_rate: self.outcomes.iter().filter(|o| **o == Some(true)).count() as f64 / k,
            own_lane_fraction: self.lane / k,
            mean_abs_dsteer: self.dsteer / k,
            mean_return: self.ret / k,
            crash_rate: self.crashes as f64 / k,
            mean_length: self.length / k,
            track: track.to_string(),
            weather: weather.to_string(),
            outcomes: self
                .outcomes
                .iter()
                .map(|o| match o {
                    Some(true) => '1',
                    Some(false) => '0',
                    None => '-',
                })
                .collect(),
            failures: self.failures.clone(),
        }
    }
}

/// The step budget of an evaluation: `episodes × sim.max_episode_steps` (what
/// [`evaluate`]'s progress counts up to).
pub fn step_budget(cfg: &Config, episodes: usize) -> u64 {
    episodes as u64 * cfg.sim.max_episode_steps as u64
}

/// Runs `episodes` greedy episodes, `cfg.eval.envs` at a time, with track seeds
/// `cfg.eval.seed + k`, in `cfg.eval.lanes` groups (see [`Lane`]). After every step `progress`
/// hears how much of the [`step_budget`] is done (an episode that ends early counts its
/// remaining steps as done).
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
    let mut lanes: Vec<Lane> = Vec::new();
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
        Lane::fill(&mut lanes, e, &scenarios, start)?;
        let mut book = Book {
            recorder: recorder.as_mut(),
            finished: |episode: usize, tally: &EpisodeTally, ended: &Episode| {
                totals.add(episode, tally, ended, e.cfg);
                done.set(done.get() + limit.saturating_sub(tally.steps as u64));
            },
            stepped: |steps| {
                done.set(done.get() + steps);
                progress(done.get());
            },
        };
        drive_wave(e, &mut lanes, &mut book)?;
        start += n;
    }
    if let Some(rec) = recorder {
        rec.close()?;
    }
    Ok(totals.report(episodes, e.track, e.weather))
}

/// Where a wave's steps are told: the recorder, each finished episode's tally and the
/// episode itself (its last step, its road), and how many episodes took each step.
struct Book<'r, F, S> {
    recorder: Option<&'r mut DatasetWriter>,
    finished: F,
    stepped: S,
}

/// A group of a wave's environments, encoded and stepped together. With two lanes one lane's
/// cameras render while the other's frames are encoded and its actions chosen: each
/// environment still goes frame → latent → action → step in turn, so the episodes are the
/// same as with one lane (`tests/eval.rs` holds them equal).
struct Lane {
    env: VecEnv,
    /// The number of the lane's first episode.
    first_episode: usize,
    scenarios: Vec<Scenario>,
    tallies: Vec<EpisodeTally>,
    active: Vec<bool>,
    /// Whether it stepped since it was last booked.
    stepped: bool,
    latents: Vec<f32>,
    /// The label images in the class colours, for an encoder that reads them.
    labels: Vec<u8>,
    /// Each environment's action before its current frame (`None` at an episode's start).
    previous: Vec<Option<u8>>,
    /// The policy's input rows, when it sees the previous action.
    inputs: Vec<f32>,
    actions: Vec<usize>,
}

impl Lane {
    /// `e.cfg.eval.lanes` lanes (as many as there are scenarios, at most) for a wave of
    /// `scenarios`, episodes numbered from `first_episode`; the environments of `lanes` are
    /// reset and reused where the sizes match.
    fn fill(
        lanes: &mut Vec<Lane>,
        e: &Evaluation<'_>,
        scenarios: &[Scenario],
        first_episode: usize,
    ) -> Result<(), SimError> {
        let n = scenarios.len();
        let count = e.cfg.eval.lanes.clamp(1, 2).min(n.max(1));
        let sizes: Vec<usize> = (0..count)
            .map(|k| n / count + usize::from(k < n % count))
            .collect();
        if lanes.len() != count || lanes.iter().zip(&sizes).any(|(l, &s)| l.env.len() != s) {
            lanes.clear();
        }
        let mut at = 0;
        for (k, &size) in sizes.iter().enumerate() {
            let own = &scenarios[at..at + size];
            match lanes.get_mut(k) {
                Some(lane) => {
                    lane.env
                        .reset(&own.iter().copied().enumerate().collect::<Vec<_>>())?;
                    lane.start(own, first_episode + at);
                }
                None => {
                    let env = VecEnv::new(e.cfg.sim.clone(), own, Some(e.gpu.clone()))?;
                    let mut lane = Lane {
                        env,
                        first_episode: 0,
                        scenarios: Vec::new(),
                        tallies: Vec::new(),
                        active: Vec::new(),
                        stepped: false,
                        latents: Vec::new(),
                        labels: Vec::new(),
                        previous: Vec::new(),
                        inputs: Vec::new(),
                        actions: Vec::new(),
                    };
                    lane.start(own, first_episode + at);
                    lanes.push(lane);
                }
            }
            at += size;
        }
        Ok(())
    }

    /// New episodes on `scenarios` (the environments already reset to them).
    fn start(&mut self, scenarios: &[Scenario], first_episode: usize) {
        self.first_episode = first_episode;
        self.scenarios = scenarios.to_vec();
        self.tallies = vec![EpisodeTally::default(); scenarios.len()];
        self.active = vec![true; scenarios.len()];
        self.previous = vec![None; scenarios.len()];
        self.stepped = false;
    }

    fn busy(&self) -> bool {
        self.active.iter().any(|a| *a)
    }

    /// Encodes the frames the environments show and chooses the actions.
    fn think(&mut self, e: &Evaluation<'_>) {
        if !self.busy() {
            return;
        }
        let n = self.scenarios.len();
        let frames = env_frames(e.encoder.reads_labels(), &self.env, &mut self.labels);
        e.encoder.encode_into(frames, n, &mut self.latents);
        debug_assert_eq!(self.latents.len(), n * LATENT_DIM);
        e.policy.greedy_after_into(
            &self.latents,
            &self.previous,
            &mut self.inputs,
            &mut self.actions,
        );
    }

    /// Steps every environment with its chosen action; finished episodes are parked on a
    /// fresh copy of their scenario (and ignored).
    fn step(&mut self) -> Result<(), SimError> {
        if !self.busy() {
            return Ok(());
        }
        let parked: Vec<(usize, Scenario)> = (0..self.scenarios.len())
            .filter(|&i| !self.active[i] && self.env.infos()[i].done())
            .map(|i| (i, self.scenarios[i]))
            .collect();
        if !parked.is_empty() {
            self.env.reset(&parked)?;
        }
        self.env.step(&self.actions)?;
        for (before, &a) in self.previous.iter_mut().zip(&self.actions) {
            *before = Some(a as u8);
        }
        self.stepped = true;
        Ok(())
    }

    /// Tallies (and records) the step just taken, in environment order.
    fn book<F, S>(&mut self, book: &mut Book<'_, F, S>) -> Result<(), EvalError>
    where
        F: FnMut(usize, &EpisodeTally, &Episode),
        S: FnMut(u64),
    {
        if !std::mem::take(&mut self.stepped) {
            return Ok(());
        }
        (book.stepped)(self.active.iter().filter(|a| **a).count() as u64);
        for i in 0..self.scenarios.len() {
            if !self.active[i] {
                continue;
            }
            let info = self.env.infos()[i];
            self.tallies[i].add(&info);
            if let Some(rec) = book.recorder.as_deref_mut() {
                let (episode, seed) = (self.first_episode + i, self.scenarios[i].seed);
                record_step(rec, episode, seed, &info, &self.env, i)?;
            }
            if info.done() {
                self.active[i] = false;
                let ended = self.env.episode(i);
                (book.finished)(self.first_episode + i, &self.tallies[i], ended);
            }
        }
        Ok(())
    }
}

/// Drives a wave to the ends of its episodes. With two lanes, each lane steps while the other
/// thinks (`rayon::join`: the render on one core, the encoder on the other); with one, a lane
/// thinks, steps and is booked in turn.
fn drive_wave<F, S>(
    e: &Evaluation<'_>,
    lanes: &mut [Lane],
    book: &mut Book<'_, F, S>,
) -> Result<(), EvalError>
where
    F: FnMut(usize, &EpisodeTally, &Episode),
    S: FnMut(u64),
{
    lanes[0].think(e);
    while lanes.iter().any(Lane::busy) {
        match lanes {
            [lane] => {
                lane.step()?;
                lane.book(book)?;
                lane.think(e);
            }
            [a, b] => {
                let (stepped, ()) = rayon::join(|| a.step(), || b.think(e));
                stepped?;
                a.book(book)?;
                let (stepped, ()) = rayon::join(|| b.step(), || a.think(e));
                stepped?;
                b.book(book)?;
            }
            _ => unreachable!("`Lane::fill` makes one or two lanes"),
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
    let (mut previous, mut inputs, mut greedy) = (None, Vec::new(), Vec::new());
    let mut labels = Vec::new();
    loop {
        let latent = encoder.encode(env_frames(encoder.reads_labels(), &env, &mut labels), 1);
        policy.greedy_after_into(&latent, &[previous], &mut inputs, &mut greedy);
        let action = greedy[0];
        previous = Some(action as u8);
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
