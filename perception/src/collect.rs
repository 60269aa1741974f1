//! Recording the data set: random driving (a random steering value held for a random number of
//! steps, so the car also leaves its lane) from random places along every track kind, in every
//! weather, written to one MCAP file.

use crate::dataset::{DatasetError, DatasetStats, DatasetWriter, FrameInfo, count_classes};
use latentdrive_common::Rng;
use latentdrive_common::classes::NUM_CLASSES;
use latentdrive_common::config::{CollectConfig, SimConfig, TrackKind, Weather};
use latentdrive_sim::episode::{OWN_LANE_D, max_drive};
use latentdrive_sim::track::{START_S, Track};
use latentdrive_sim::{Episode, Gpu, Scenario, SimError, VecEnv};
use std::path::Path;
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

/// What a collection produced.
#[derive(Clone, Debug)]
pub struct CollectSummary {
    pub episodes: u64,
    pub steps: u64,
    pub stats: DatasetStats,
}

/// The scenario of episode `k`: `kinds` and weathers in turn, every pair equally often.
fn scenario_of(kinds: &[TrackKind], k: u64, seed: u64) -> Scenario {
    let tracks = kinds.len() as u64;
    let weathers = Weather::ALL.len() as u64;
    Scenario {
        track: kinds[(k % tracks) as usize],
        // Shifted per round so that every track meets every weather.
        weather: Weather::ALL[((k % weathers + k / (tracks * weathers)) % weathers) as usize],
        seed: seed.wrapping_mul(1_000_003).wrapping_add(k),
    }
}

/// A random start: anywhere along the track, somewhere around the own lane, turned a little.
fn start_episode(cfg: &SimConfig, scenario: Scenario, rng: &mut Rng) -> Episode {
    let track = Arc::new(Track::generate(
        scenario.track,
        scenario.seed,
        max_drive(cfg),
    ));
    let s = rng.range(
        START_S as f64,
        (track.length() as f64 - 140.0).max(START_S as f64 + 1.0),
    ) as f32;
    let d = OWN_LANE_D + rng.range(-1.5, 2.5) as f32;
    let yaw = rng.range(-0.25, 0.25) as f32;
    Episode::on_track(cfg, scenario, track, s, d, yaw)
}

struct Driver {
    action: usize,
    left: u32,
}

/// Records `collect.episodes` episodes into `out`, calling `progress(episodes_done)`.
// Long because one loop drives every environment in lockstep (record, reset, held random
// actions, step), all drawing from one random stream whose order decides the dataset (CI's
// encoder test set is recorded with it): a split would hide that order.
pub fn collect(
    sim: &SimConfig,
    collect: &CollectConfig,
    held_out: &[Weather],
    out: &Path,
    gpu: Arc<Gpu>,
    mut progress: impl FnMut(u64),
) -> Result<CollectSummary, CollectError> {
    let mut cfg = sim.clone();
    cfg.max_episode_steps = collect.max_episode_steps;
    let mut rng = Rng::stream(collect.seed, 0xC011EC7);
    let total = collect.episodes as u64;
    let n = collect.envs.min(total as usize);
    let mut next = 0u64;
    let mut first = Vec::with_capacity(n);
    for _ in 0..n {
        first.push(scenario_of(&collect.tracks, next, collect.seed));
        next += 1;
    }
    let mut env = VecEnv::new(cfg.clone(), &first, Some(gpu))?;
    env.reset_episodes(
        first
            .iter()
            .enumerate()
            .map(|(i, s)| (i, start_episode(&cfg, *s, &mut rng)))
            .collect(),
    )?;
    let mut episode_of: Vec<u64> = (0..n as u64).collect();
    let mut active = vec![true; n];
    let mut drivers: Vec<Driver> = (0..n).map(|_| Driver { action: 0, left: 0 }).collect();
    let mut writer = DatasetWriter::create(out)?;
    let mut counts = [0u64; NUM_CLASSES];
    let (mut frames, mut train_frames, mut steps, mut finished) = (0u64, 0u64, 0u64, 0u64);
    let n_actions = cfg.actions.len() as u64;
    while active.iter().any(|a| *a) {
        // Record, then reset the environments whose episode ended.
        let mut resets = Vec::new();
        for i in 0..n {
            if !active[i] {
                continue;
            }
            let info = env.infos()[i];
            if info.step % collect.frame_every == 0 {
                let scenario = env.episode(i).scenario;
                let meta = FrameInfo {
                    track: scenario.track,
                    weather: scenario.weather,
                    seed: scenario.seed,
                    episode: episode_of[i],
                    step: info.step,
                };
                writer.write(&meta, env.rgb(i), env.labels(i))?;
                frames += 1;
                if !held_out.contains(&scenario.weather) {
                    train_frames += 1;
                    count_classes(env.labels(i), &mut counts);
                }
            }
            if info.done() {
                finished += 1;
                progress(finished);
                if next < total {
                    let s = scenario_of(&collect.tracks, next, collect.seed);
                    resets.push((i, start_episode(&cfg, s, &mut rng)));
                    episode_of[i] = next;
                    next += 1;
                } else {
                    active[i] = false;
                }
            }
        }
        if !resets.is_empty() {
            env.reset_episodes(resets)?;
        }
        if !active.iter().any(|a| *a) {
            break;
        }
        let actions: Vec<usize> = (0..n)
            .map(|i| {
                let d = &mut drivers[i];
                if d.left == 0 {
                    d.action = rng.below(n_actions) as usize;
                    d.left = 1 + rng.below(collect.max_hold_steps as u64) as u32;
                }
                d.left -= 1;
                d.action
            })
            .collect();
        // Finished environments keep stepping their last episode (its frames are not
        // recorded) until all are done: one VecEnv step moves every environment.
        for (i, &on) in active.iter().enumerate() {
            if !on && env.infos()[i].done() {
                let s = env.episode(i).scenario;
                env.reset_episodes(vec![(i, start_episode(&cfg, s, &mut rng))])?;
            }
        }
        env.step(&actions)?;
        steps += active.iter().filter(|a| **a).count() as u64;
    }
    let stats = DatasetStats::from_counts(counts, frames, train_frames, held_out.to_vec());
    writer.finish(&stats)?;
    Ok(CollectSummary {
        episodes: finished,
        steps,
        stats,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_track_meets_every_weather() {
        for kinds in [&TrackKind::ORIGINAL[..], &TrackKind::ALL[..]] {
            let mut pairs = std::collections::HashSet::new();
            let all = (kinds.len() * Weather::ALL.len()) as u64;
            for k in 0..2 * all {
                let s = scenario_of(kinds, k, 1);
                pairs.insert((s.track, s.weather));
            }
            assert_eq!(pairs.len() as u64, all);
        }
    }
}
