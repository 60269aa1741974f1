//! Training-image changes beyond the photometric ones of [`crate::train::augment`], for the
//! weathers held out of training: low light with a lamp-lit patch, and rain-like streaks.
//! Each is a family of changes drawn at random, not the sim's `night` or `heavy-rain` shading;
//! like every augmentation here, they leave the labels alone.

use latentdrive_common::Rng;
use latentdrive_common::config::PerceptionConfig;
use latentdrive_sim::IMAGE_SIZE;

/// How often each extra change is applied, as shares of the augmented images.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Extra {
    /// Share made dark but for a lit patch ([`darken`]).
    pub dark: f64,
    /// Share crossed by streaks ([`streaks`]).
    pub streaks: f64,
}

impl Extra {
    pub fn of(cfg: &PerceptionConfig) -> Extra {
        Extra {
            dark: cfg.augment_dark,
            streaks: cfg.augment_streaks,
        }
    }

    /// Applies each change with its share. Draws nothing from `rng` when both shares are 0,
    /// so that recipes without them see the same random numbers as before they existed.
    pub fn apply(&self, rgb: &mut [u8], rng: &mut Rng) {
        if self.dark > 0.0 && rng.chance(self.dark) {
            darken(rgb, rng);
        }
        if self.streaks > 0.0 && rng.chance(self.streaks) {
            streaks(rgb, rng);
        }
    }
}

/// Low light: every pixel scaled to an ambient 3–30 % of its brightness, except inside a soft
/// ellipse low in the frame (where a lamp would light the road ahead), lit to 60–160 % with a
/// slightly warm or cool tint; then sensor noise (standard deviation up to 3 % of full scale).
pub fn darken(rgb: &mut [u8], rng: &mut Rng) {
    let size = IMAGE_SIZE as f64;
    let ambient = rng.range(0.03, 0.3);
    let peak = rng.range(0.6, 1.6);
    let (cx, cy) = (rng.range(0.3, 0.7) * size, rng.range(0.55, 1.0) * size);
    let (rx, ry) = (rng.range(0.2, 0.6) * size, rng.range(0.15, 0.45) * size);
    // Inner share of the ellipse lit fully; beyond it the light fades to ambient at its edge.
    let core = rng.range(0.2, 0.7);
    let warm = rng.range(-0.1, 0.1);
    let tint = [1.0 + warm, 1.0, 1.0 - warm];
    let noise = rng.range(0.0, 0.03);
    for (pixel, px) in rgb.chunks_exact_mut(3).enumerate() {
        let (x, y) = (
            (pixel % IMAGE_SIZE as usize) as f64,
            (pixel / IMAGE_SIZE as usize) as f64,
        );
        let d = (((x - cx) / rx).powi(2) + ((y - cy) / ry).powi(2)).sqrt();
        let beam = 1.0 - smoothstep(core, 1.0, d);
        let light = ambient + (peak - ambient) * beam;
        // Roughly Gaussian: the sum of three uniforms, centred, has standard deviation 0.5.
        let grain = noise * 2.0 * (rng.f64() + rng.f64() + rng.f64() - 1.5);
        for (k, v) in px.iter_mut().enumerate() {
            let lit = *v as f64 / 255.0 * light * if beam > 0.0 { tint[k] } else { 1.0 };
            *v = ((lit + grain).clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
}

/// Rain-like streaks: slanted segments (slant −0.4…0.4 pixels across per pixel down, 4–16
/// pixels long, in 5–30 % of the slanted columns' segments) blended 20–50 % towards a light
/// grey.
pub fn streaks(rgb: &mut [u8], rng: &mut Rng) {
    let slant = rng.range(-0.4, 0.4);
    let density = rng.range(0.05, 0.3);
    let length = rng.range(4.0, 16.0);
    let gap = length * rng.range(1.2, 3.0);
    let alpha = rng.range(0.2, 0.5);
    let grey = rng.range(0.6, 0.9) * 255.0;
    let salt = rng.next_u64();
    let size = IMAGE_SIZE as usize;
    for (pixel, px) in rgb.chunks_exact_mut(3).enumerate() {
        let (x, y) = ((pixel % size) as f64, (pixel / size) as f64);
        let column = (x + slant * y).floor() as i64;
        let offset = (hash(salt, column, -1) % 1024) as f64 / 1024.0 * gap;
        let along = (y + offset) / gap;
        let segment = along.floor() as i64;
        let on = (hash(salt, column, segment) % 1024) as f64 / 1024.0 < density
            && along.fract() * gap < length;
        if on {
            for v in px.iter_mut() {
                *v = (*v as f64 + (grey - *v as f64) * alpha).round() as u8;
            }
        }
    }
}

fn smoothstep(lo: f64, hi: f64, x: f64) -> f64 {
    let t = ((x - lo) / (hi - lo)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// A well-mixed hash of a salt and two coordinates (SplitMix64's finalizer).
fn hash(salt: u64, a: i64, b: i64) -> u64 {
    let mut z = salt
        ^ (a as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (b as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_sim::RGB_BYTES;

    fn grey(level: u8) -> Vec<u8> {
        vec![level; RGB_BYTES]
    }

    fn mean(rgb: &[u8], rows: std::ops::Range<usize>) -> f64 {
        let size = IMAGE_SIZE as usize;
        let px = &rgb[rows.start * size * 3..rows.end * size * 3];
        px.iter().map(|&v| v as f64).sum::<f64>() / px.len() as f64
    }

    #[test]
    fn darkening_leaves_the_top_dark_and_lights_a_patch_below() {
        for seed in 0..20 {
            let mut rgb = grey(200);
            darken(&mut rgb, &mut Rng::new(seed));
            // The top 12 rows are above every ellipse (centre ≥ 0.55 × 128, vertical radius
            // ≤ 0.45 × 128, so its top is at row 12.8 or below): at most 30 % of 200, plus noise.
            let top = mean(&rgb, 0..12);
            assert!(top < 0.3 * 200.0 + 3.0, "seed {seed}: top {top:.1}");
            // The brightest bottom-half row is lit well above the ambient level.
            let size = IMAGE_SIZE as usize;
            let brightest = (64..size).map(|r| mean(&rgb, r..r + 1)).fold(0.0, f64::max);
            assert!(
                brightest > top + 20.0,
                "seed {seed}: {brightest:.1} vs {top:.1}"
            );
        }
    }

    #[test]
    fn streaks_cover_part_of_the_frame_and_only_lighten_a_dark_one() {
        for seed in 0..20 {
            let mut rgb = grey(40);
            streaks(&mut rgb, &mut Rng::new(seed));
            let changed = rgb.chunks_exact(3).filter(|p| p[0] != 40).count();
            let share = changed as f64 / (RGB_BYTES / 3) as f64;
            assert!(
                (0.005..0.3).contains(&share),
                "seed {seed}: {share:.3} streaked"
            );
            assert!(
                rgb.iter().all(|&v| v >= 40),
                "seed {seed}: a streak darkened"
            );
        }
    }

    #[test]
    fn the_changes_are_deterministic_and_off_draws_nothing() {
        let extra = Extra {
            dark: 1.0,
            streaks: 1.0,
        };
        let (mut a, mut b) = (grey(120), grey(120));
        extra.apply(&mut a, &mut Rng::new(3));
        extra.apply(&mut b, &mut Rng::new(3));
        assert_eq!(a, b);
        assert_ne!(a, grey(120));
        let mut rng = Rng::new(9);
        let mut c = grey(120);
        Extra::default().apply(&mut c, &mut rng);
        assert_eq!(c, grey(120));
        assert_eq!(rng, Rng::new(9), "no share, no draw");
    }
}
