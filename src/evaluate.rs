//! Greedy evaluation of a policy folder (a checkpoint, a run folder's newest checkpoint, an
//! experiment's kept policy or a shipped `models/policy-*`), with the encoder and action set it
//! was trained with: what `eval`, `train --eval-episodes`, `experiment` and the shipped
//! policies' regression test all run.

use crate::progress::Progress;
use anyhow::{Context, Result};
use latentdrive_actor::eval::{
    EvalReport, Evaluation, Snapshot, drive_snapshots, evaluate, step_budget,
};
use latentdrive_common::classes::colorize;
use latentdrive_common::config::{Config, TrackKind, Weather};
use latentdrive_common::image::{hstack, vstack, write_rgb_png};
use latentdrive_perception::LatentEncoder;
use latentdrive_policy::{QPolicy, folder};
use latentdrive_sim::{Gpu, IMAGE_SIZE};
use std::path::Path;

/// A policy ready to drive: its network, the encoder it was trained with, its configuration
/// (its own action set, reward and encoder, with the caller's `[eval]` section).
pub struct Driver {
    pub policy: QPolicy,
    pub encoder: LatentEncoder,
    pub config: Config,
}

impl Driver {
    /// Loads the policy `path` names and its encoder.
    pub fn load(config: &Config, path: &Path) -> Result<Driver> {
        let saved = folder::load(path, config)?;
        let mut cfg = saved.config;
        cfg.eval = config.eval.clone();
        latentdrive_perception::encoder::set_threads(config.perception.threads);
        let encoder_dir = Path::new(&cfg.actor.encoder);
        let encoder = LatentEncoder::load(encoder_dir).with_context(|| {
            format!(
                "loading the encoder the policy was trained with ({})",
                encoder_dir.display()
            )
        })?;
        Ok(Driver {
            policy: saved.policy,
            encoder,
            config: cfg,
        })
    }

    fn evaluation(&self, track: TrackKind, weather: Weather) -> Result<Evaluation<'_>> {
        Ok(Evaluation {
            cfg: &self.config,
            policy: &self.policy,
            encoder: &self.encoder,
            track,
            weather,
            gpu: Gpu::new()?,
        })
    }

    /// A progress display for an evaluation of `episodes` (it counts the episodes' steps).
    pub fn progress(&self, episodes: usize) -> Progress {
        Progress::new(step_budget(&self.config, episodes), "eval steps")
    }

    /// `episodes` greedy episodes on `track` in `weather`, on the evaluation seeds.
    pub fn evaluate(
        &self,
        track: TrackKind,
        weather: Weather,
        episodes: usize,
        record: Option<&Path>,
        progress: &Progress,
    ) -> Result<EvalReport> {
        anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
        let e = self.evaluation(track, weather)?;
        let report = evaluate(&e, episodes, record, |k| progress.set(k))?;
        progress.finish();
        Ok(report)
    }

    /// The first evaluation episode's frames, every `every` steps.
    pub fn snapshots(
        &self,
        track: TrackKind,
        weather: Weather,
        every: u32,
    ) -> Result<Vec<Snapshot>> {
        let e = self.evaluation(track, weather)?;
        let (shots, last) = drive_snapshots(&e, self.config.eval.seed, every)?;
        tracing::info!(
            steps = last.step,
            crashed = last.crashed,
            "picture strip: {} frames",
            shots.len()
        );
        Ok(shots)
    }
}

/// Height of the steering gauge under each frame of a picture strip.
const GAUGE_HEIGHT: u32 = 20;

/// A `width × GAUGE_HEIGHT` RGB gauge: a grey track, a centre tick, and a blue bar from the
/// centre to `steer / full_scale` of the half-width (right of centre: steering right).
fn steering_gauge(steer: f32, full_scale: f32, width: u32) -> Vec<u8> {
    let mut img = vec![235u8; (width * GAUGE_HEIGHT * 3) as usize];
    let centre = width as f32 / 2.0;
    let end = centre + (steer / full_scale.max(1e-6)).clamp(-1.0, 1.0) * (centre - 2.0);
    let (lo, hi) = if end < centre {
        (end, centre)
    } else {
        (centre, end)
    };
    for y in 4..GAUGE_HEIGHT - 4 {
        for x in 0..width {
            let xf = x as f32 + 0.5;
            let colour = if (xf - centre).abs() < 1.0 {
                [40, 40, 40]
            } else if xf >= lo && xf <= hi {
                [30, 90, 200]
            } else {
                continue;
            };
            let at = ((y * width + x) * 3) as usize;
            img[at..at + 3].copy_from_slice(&colour);
        }
    }
    img
}

/// The picture strip of `latentdrive eval --strip`: the first evaluation episode, `frames`
/// evenly spaced frames, each RGB above labels above its steering gauge.
pub fn write_strip(
    driver: &Driver,
    track: TrackKind,
    weather: Weather,
    frames: u32,
    path: &Path,
) -> Result<()> {
    let cfg = &driver.config;
    let every = cfg.sim.max_episode_steps.div_ceil(frames);
    let shots = driver.snapshots(track, weather, every)?;
    let full_scale = cfg.sim.actions.iter().fold(0.0f32, |m, a| m.max(a.abs()));
    let columns: Vec<Vec<u8>> = shots
        .iter()
        .map(|s| {
            let labels = colorize(&s.labels);
            let gauge = steering_gauge(s.steer, full_scale, IMAGE_SIZE);
            vstack(
                &[
                    (&s.rgb, IMAGE_SIZE),
                    (&labels, IMAGE_SIZE),
                    (&gauge, GAUGE_HEIGHT),
                ],
                IMAGE_SIZE,
                2,
            )
            .0
        })
        .collect();
    let height = IMAGE_SIZE * 2 + GAUGE_HEIGHT + 4;
    let refs: Vec<(&[u8], u32)> = columns.iter().map(|c| (c.as_slice(), IMAGE_SIZE)).collect();
    let (img, width) = hstack(&refs, height, 2);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    write_rgb_png(path, width, height, &img)?;
    Ok(())
}
