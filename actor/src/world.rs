//! The environments and the encoder, for the actor's loop: actions in, step reports and latents
//! out, through buffers kept between steps (`actor/tests/alloc.rs` counts the allocations).

use crate::agent::{Agent, Ended, latents_into};
use latentdrive_common::config::Config;
use latentdrive_common::net::Clock;
use latentdrive_common::status::ActorTimes;
use latentdrive_common::transition::{LATENT_DIM, Latent};
use latentdrive_perception::LatentEncoder;
use latentdrive_sim::{Gpu, Scenario, SimError, StepInfo, VecEnv};
use std::sync::Arc;

/// The environments and the encoder: actions in, step reports and latents out, through buffers
/// kept between steps.
pub struct World {
    pub env: VecEnv,
    encoder: LatentEncoder,
    /// The last step's reports.
    pub infos: Vec<StepInfo>,
    flat: Vec<f32>,
    rgb: Vec<u8>,
}

impl World {
    /// `cfg.sim`'s environments on `scenarios`, rendered on `gpu`, encoded by `encoder`.
    pub fn new(
        cfg: &Config,
        scenarios: &[Scenario],
        encoder: LatentEncoder,
        gpu: Arc<Gpu>,
    ) -> Result<World, SimError> {
        let env = VecEnv::new(cfg.sim.clone(), scenarios, Some(gpu))?;
        Ok(World {
            env,
            encoder,
            infos: Vec::new(),
            flat: Vec::new(),
            rgb: Vec::new(),
        })
    }

    /// The encoder.
    pub fn encoder(&self) -> &LatentEncoder {
        &self.encoder
    }

    /// The latents of the frames the envs show now.
    pub fn latents_now(&mut self) -> Vec<Latent> {
        let mut out = Vec::new();
        self.encode(&mut out);
        out
    }

    /// One step of every env (physics, reward, cameras); the reports land in `infos`.
    pub fn step(&mut self, actions: &[usize]) -> Result<(), SimError> {
        let infos = self.env.step(actions)?;
        self.infos.clear();
        self.infos.extend_from_slice(infos);
        Ok(())
    }

    /// The latents of every env's current frame, into `into`.
    pub fn encode(&mut self, into: &mut Vec<Latent>) {
        let n = self.env.len();
        self.encoder
            .encode_into(self.env.rgb_batch(), n, &mut self.flat);
        latents_into(&self.flat, into);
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
        let resets: Vec<_> = ended.iter().map(|e| (e.env, e.next)).collect();
        self.env.reset(&resets)?;
        clock.lap(&mut time.render_ms);
        self.rgb.clear();
        for e in ended {
            self.rgb.extend_from_slice(self.env.rgb(e.env));
        }
        self.encoder
            .encode_into(&self.rgb, ended.len(), &mut self.flat);
        for (e, latent) in ended.iter().zip(self.flat.chunks_exact(LATENT_DIM)) {
            let mut l = [0f32; LATENT_DIM];
            l.copy_from_slice(latent);
            agent.restart(e.env, l);
        }
        clock.lap(&mut time.encode_ms);
        Ok(())
    }
}
