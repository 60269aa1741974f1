//! The environments and the encoder, for the actor's loop: actions in, step reports and latents
//! out, through buffers kept between steps (`actor/tests/alloc.rs` counts the allocations).
//!
//! The environments may run in two lanes (`actor.lanes`): the second lane's cameras render while
//! the first lane's frames are encoded. Every environment's frame, latent and step are what one
//! lane gives; only the order in which the work is done changes.
//!
//! With `actor.augment_dark` or `actor.augment_streaks`, the encoder sees changed copies of the
//! training frames (perception's low-light and streak augmentations), each env drawing from its
//! own random stream: the frames the envs show stay as rendered, and lanes and restarts still
//! change nothing.
//!
//! An encoder whose manifest says it reads labels (the label autoencoder,
//! `models/encoder-ceiling`) sees each env's true label image in the class colours instead of
//! its camera: the privileged driver, whose latent is what a perfect perception would give
//! (the same in every weather). Frame changes do not apply to labels.

use crate::agent::{Agent, Ended};
use latentdrive_common::Rng;
use latentdrive_common::classes::colorize_into;
use latentdrive_common::config::Config;
use latentdrive_common::net::Clock;
use latentdrive_common::status::ActorTimes;
use latentdrive_common::transition::{LATENT_DIM, Latent};
use latentdrive_perception::LatentEncoder;
use latentdrive_perception::augment::Extra;
use latentdrive_perception::encoder::env_frames;
use latentdrive_sim::{Episode, Gpu, RGB_BYTES, Scenario, SimError, StepInfo, VecEnv};
use std::sync::Arc;

/// The environments and the encoder: actions in, step reports and latents out, through buffers
/// kept between steps.
pub struct World {
    /// Consecutive groups of the environments (one, or two of nearly equal size).
    lanes: Vec<VecEnv>,
    encoder: LatentEncoder,
    /// The last step's reports.
    pub infos: Vec<StepInfo>,
    /// Each lane's latents, flat.
    flat: [Vec<f32>; 2],
    rgb: Vec<u8>,
    /// What the encoder is shown of each env.
    view: View,
}

/// What the encoder is shown: the camera (changed first, when the config asks for changes),
/// or the label image in the class colours, built into a buffer per lane.
enum View {
    Camera(Option<FrameChanges>),
    Labels([Vec<u8>; 2]),
}

impl View {
    fn of(cfg: &Config, scenarios: &[Scenario], encoder: &LatentEncoder) -> View {
        if encoder.reads_labels() {
            View::Labels([Vec::new(), Vec::new()])
        } else {
            View::Camera(FrameChanges::of(cfg, scenarios))
        }
    }

    /// What the encoder sees of `lane`'s frames (envs `envs` of the world), in buffer `slot`.
    fn of_lane<'a>(
        &'a mut self,
        lane: &'a VecEnv,
        envs: std::ops::Range<usize>,
        slot: usize,
    ) -> &'a [u8] {
        match self {
            View::Camera(changes) => seen(changes, lane.rgb_batch(), envs, slot),
            View::Labels(frames) => env_frames(true, lane, &mut frames[slot]),
        }
    }
}

/// The training frames' changes before they are encoded: each env's own random stream and
/// a changed copy of each lane's frames.
struct FrameChanges {
    extra: Extra,
    rngs: Vec<Rng>,
    frames: [Vec<u8>; 2],
}

/// Stream of the frame changes' generators (an env's is seeded by its first scenario's seed,
/// which is distinct across actors and envs).
const CHANGES_STREAM: u64 = 0xF4A3_0000;

impl FrameChanges {
    fn of(cfg: &Config, scenarios: &[Scenario]) -> Option<FrameChanges> {
        let extra = Extra {
            dark: cfg.actor.augment_dark,
            streaks: cfg.actor.augment_streaks,
        };
        (extra != Extra::default()).then(|| FrameChanges {
            extra,
            rngs: scenarios
                .iter()
                .map(|s| Rng::stream(s.seed, CHANGES_STREAM))
                .collect(),
            frames: [Vec::new(), Vec::new()],
        })
    }
}

/// What the encoder sees of `rgb`, the frames of `envs` in order: `rgb` itself without
/// changes, else a changed copy in buffer `slot`.
fn seen<'a>(
    changes: &'a mut Option<FrameChanges>,
    rgb: &'a [u8],
    envs: impl Iterator<Item = usize>,
    slot: usize,
) -> &'a [u8] {
    let Some(c) = changes else { return rgb };
    let copy = &mut c.frames[slot];
    copy.clear();
    copy.extend_from_slice(rgb);
    for (frame, env) in copy.chunks_exact_mut(RGB_BYTES).zip(envs) {
        c.extra.apply(frame, &mut c.rngs[env]);
    }
    copy
}

impl World {
    /// `cfg.sim`'s environments on `scenarios`, rendered on `gpu`, encoded by `encoder`, in
    /// `cfg.actor.lanes` lanes.
    pub fn new(
        cfg: &Config,
        scenarios: &[Scenario],
        encoder: LatentEncoder,
        gpu: Arc<Gpu>,
    ) -> Result<World, SimError> {
        let n = scenarios.len();
        let count = cfg.actor.lanes.clamp(1, 2).min(n.max(1));
        let first = n.div_ceil(count);
        let lanes = scenarios
            .chunks(first.max(1))
            .map(|own| VecEnv::new(cfg.sim.clone(), own, Some(gpu.clone())))
            .collect::<Result<Vec<_>, _>>()?;
        let view = View::of(cfg, scenarios, &encoder);
        let mut world = World {
            lanes,
            encoder,
            infos: Vec::with_capacity(n),
            flat: [Vec::new(), Vec::new()],
            rgb: Vec::new(),
            view,
        };
        world.gather_infos();
        Ok(world)
    }

    /// The encoder.
    pub fn encoder(&self) -> &LatentEncoder {
        &self.encoder
    }

    /// The environments.
    pub fn len(&self) -> usize {
        self.lanes.iter().map(VecEnv::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Environment `i`'s lane and its index there.
    fn locate(&self, mut i: usize) -> (usize, usize) {
        for (k, lane) in self.lanes.iter().enumerate() {
            if i < lane.len() {
                return (k, i);
            }
            i -= lane.len();
        }
        panic!("env index out of range")
    }

    /// Environment `i`'s episode.
    pub fn episode(&self, i: usize) -> &Episode {
        let (k, j) = self.locate(i);
        self.lanes[k].episode(j)
    }

    /// Environment `i`'s latest RGB image.
    pub fn rgb(&self, i: usize) -> &[u8] {
        let (k, j) = self.locate(i);
        self.lanes[k].rgb(j)
    }

    /// Environment `i`'s latest label image (class ids).
    pub fn labels(&self, i: usize) -> &[u8] {
        let (k, j) = self.locate(i);
        self.lanes[k].labels(j)
    }

    /// The latents of the frames the envs show now.
    pub fn latents_now(&mut self) -> Vec<Latent> {
        let mut out = Vec::new();
        self.encode(&mut out);
        out
    }

    fn gather_infos(&mut self) {
        self.infos.clear();
        for lane in &self.lanes {
            self.infos.extend_from_slice(lane.infos());
        }
    }

    /// One step of every env (physics, reward, cameras); the reports land in `infos`.
    pub fn step(&mut self, actions: &[usize]) -> Result<(), SimError> {
        if actions.len() != self.len() {
            return Err(SimError::WrongActionCount {
                got: actions.len(),
                want: self.len(),
            });
        }
        let mut at = 0;
        for lane in &mut self.lanes {
            lane.step(&actions[at..at + lane.len()])?;
            at += lane.len();
        }
        self.gather_infos();
        Ok(())
    }

    /// The latents of every env's current frame, into `into`.
    pub fn encode(&mut self, into: &mut Vec<Latent>) {
        into.clear();
        let mut first = 0;
        for (slot, (lane, flat)) in self.lanes.iter().zip(&mut self.flat).enumerate() {
            let envs = first..first + lane.len();
            first = envs.end;
            let frames = self.view.of_lane(lane, envs, slot);
            self.encoder.encode_into(frames, lane.len(), flat);
            append_latents(flat, into);
        }
    }

    /// [`World::step`] then [`World::encode`], with the second lane's step overlapped with the
    /// first lane's encode (one lane: the two in turn). The clock's laps go to render, encode and
    /// (the overlapped part) `overlap_ms`.
    pub fn step_and_encode(
        &mut self,
        actions: &[usize],
        into: &mut Vec<Latent>,
        clock: &mut Clock,
        time: &mut ActorTimes,
    ) -> Result<(), SimError> {
        let [a, b] = &mut self.lanes[..] else {
            self.step(actions)?;
            clock.lap(&mut time.render_ms);
            self.encode(into);
            clock.lap(&mut time.encode_ms);
            return Ok(());
        };
        if actions.len() != a.len() + b.len() {
            return Err(SimError::WrongActionCount {
                got: actions.len(),
                want: a.len() + b.len(),
            });
        }
        let (first, second) = actions.split_at(a.len());
        a.step(first)?;
        clock.lap(&mut time.render_ms);
        let [flat_a, flat_b] = &mut self.flat;
        let (encoder, view) = (&self.encoder, &mut self.view);
        let lane_a: &VecEnv = a;
        let (stepped, ()) = rayon::join(
            || b.step(second),
            || {
                let frames = view.of_lane(lane_a, 0..lane_a.len(), 0);
                encoder.encode_into(frames, lane_a.len(), flat_a)
            },
        );
        stepped?;
        clock.lap(&mut time.overlap_ms);
        let frames = view.of_lane(b, a.len()..a.len() + b.len(), 1);
        encoder.encode_into(frames, b.len(), flat_b);
        into.clear();
        append_latents(flat_a, into);
        append_latents(flat_b, into);
        self.gather_infos();
        clock.lap(&mut time.encode_ms);
        Ok(())
    }

    /// Resets the envs whose episodes ended to their next scenarios and starts the agent's
    /// episodes there on their first latents; the clock's laps go to render and encode.
    pub fn restart(
        &mut self,
        ended: &[Ended],
        agent: &mut Agent,
        clock: &mut Clock,
        time: &mut ActorTimes,
    ) -> Result<(), SimError> {
        if ended.is_empty() {
            return Ok(());
        }
        for k in 0..self.lanes.len() {
            let resets: Vec<_> = ended
                .iter()
                .map(|e| (self.locate(e.env), e.next))
                .filter(|((lane, _), _)| *lane == k)
                .map(|((_, j), next)| (j, next))
                .collect();
            if !resets.is_empty() {
                self.lanes[k].reset(&resets)?;
            }
        }
        clock.lap(&mut time.render_ms);
        self.rgb.clear();
        for e in ended {
            let (k, j) = self.locate(e.env);
            match self.view {
                View::Camera(_) => self.rgb.extend_from_slice(self.lanes[k].rgb(j)),
                View::Labels(_) => colorize_into(self.lanes[k].labels(j), &mut self.rgb),
            }
        }
        let flat = &mut self.flat[0];
        let frames = match &mut self.view {
            View::Camera(changes) => seen(changes, &self.rgb, ended.iter().map(|e| e.env), 0),
            View::Labels(_) => &self.rgb,
        };
        self.encoder.encode_into(frames, ended.len(), flat);
        for (e, latent) in ended.iter().zip(flat.chunks_exact(LATENT_DIM)) {
            let mut l = [0f32; LATENT_DIM];
            l.copy_from_slice(latent);
            agent.restart(e.env, l);
        }
        clock.lap(&mut time.encode_ms);
        Ok(())
    }
}

/// Appends the latents of `flat` (row-major, 64 floats each) to `into`.
fn append_latents(flat: &[f32], into: &mut Vec<Latent>) {
    into.extend(flat.chunks_exact(LATENT_DIM).map(|c| {
        let mut l = [0f32; LATENT_DIM];
        l.copy_from_slice(c);
        l
    }));
}
