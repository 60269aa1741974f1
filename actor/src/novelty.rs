//! Count-based exploration on a hash of the latent (Tang et al. 2017, "#Exploration"): the
//! latent is hashed with SimHash — the signs of `bits` fixed random projections — and a state
//! whose hash has been visited `n` times earns the intrinsic bonus `β / √n`, added to the
//! reward of the transition that reaches it. Rarely visited states pay more.

use latentdrive_common::Rng;
use latentdrive_common::transition::{LATENT_DIM, Latent};
use std::collections::HashMap;

/// Visit counts of hashed latents.
pub struct Novelty {
    beta: f32,
    projections: Vec<[f32; LATENT_DIM]>,
    counts: HashMap<u64, u32>,
}

impl Novelty {
    /// `bits` random projections (at most 64) drawn from `seed`, bonus scale `beta`.
    pub fn new(beta: f32, bits: usize, seed: u64) -> Self {
        let mut rng = Rng::stream(seed, 0x5EED_F4A5);
        let projections = (0..bits.clamp(1, 64))
            .map(|_| {
                let mut p = [0f32; LATENT_DIM];
                for x in &mut p {
                    // A standard normal by Box–Muller.
                    let (u, v) = (rng.f64().max(1e-12), rng.f64());
                    *x = ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32;
                }
                p
            })
            .collect();
        Novelty {
            beta,
            projections,
            counts: HashMap::new(),
        }
    }

    /// SimHash of a latent.
    pub fn hash(&self, z: &Latent) -> u64 {
        self.projections.iter().enumerate().fold(0u64, |h, (k, p)| {
            let dot: f32 = p.iter().zip(z).map(|(a, b)| a * b).sum();
            h | (((dot > 0.0) as u64) << k)
        })
    }

    /// Counts a visit to `z` and returns its bonus `β / √n`, `n` the visits so far (this one
    /// included).
    pub fn visit(&mut self, z: &Latent) -> f32 {
        let n = self.counts.entry(self.hash(z)).or_insert(0);
        *n += 1;
        self.beta / (*n as f32).sqrt()
    }

    /// Distinct hashes seen.
    pub fn distinct(&self) -> usize {
        self.counts.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bonus_decays_as_beta_over_the_square_root_of_visits() {
        let mut nov = Novelty::new(0.5, 16, 1);
        let z = [0.3f32; LATENT_DIM];
        for n in 1..=50u32 {
            let b = nov.visit(&z);
            assert!((b - 0.5 / (n as f32).sqrt()).abs() < 1e-6, "visit {n}: {b}");
        }
        // A different state starts fresh.
        let mut other = [0.0f32; LATENT_DIM];
        other[0] = -5.0;
        other[1] = 4.0;
        assert_ne!(nov.hash(&other), nov.hash(&z));
        assert_eq!(nov.visit(&other), 0.5);
        assert_eq!(nov.distinct(), 2);
    }

    #[test]
    fn nearby_latents_share_a_hash_and_the_hash_is_deterministic() {
        let a = Novelty::new(1.0, 12, 7);
        let b = Novelty::new(1.0, 12, 7);
        let mut z = [0f32; LATENT_DIM];
        for (i, x) in z.iter_mut().enumerate() {
            *x = (i as f32 * 0.37).sin() * 3.0;
        }
        assert_eq!(a.hash(&z), b.hash(&z));
        let mut near = z;
        near[5] += 1e-4;
        assert_eq!(a.hash(&z), a.hash(&near));
    }
}
