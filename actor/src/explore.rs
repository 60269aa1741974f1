//! Exploration schedules.

/// The paper's ε-greedy schedule: ε falls linearly from `start` to `end` over `decay_steps`
/// environment steps (counted over all actors together), then stays at `end`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinearEpsilon {
    pub start: f64,
    pub end: f64,
    pub decay_steps: u64,
}

impl LinearEpsilon {
    pub fn at(&self, steps: u64) -> f64 {
        if self.decay_steps == 0 || steps >= self.decay_steps {
            return self.end;
        }
        self.start + (self.end - self.start) * steps as f64 / self.decay_steps as f64
    }
}

/// Ape-X's constant per-actor exploration: actor `i` of `n` uses `base^(1 + 7·i/(n−1))`
/// (a single actor uses `base`).
pub fn ape_x_epsilon(base: f64, i: usize, n: usize) -> f64 {
    if n <= 1 {
        return base;
    }
    base.powf(1.0 + 7.0 * i as f64 / (n - 1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_schedule_reaches_the_paper_value() {
        let e = LinearEpsilon {
            start: 0.9,
            end: 0.05,
            decay_steps: 100_000,
        };
        assert_eq!(e.at(0), 0.9);
        assert!((e.at(50_000) - 0.475).abs() < 1e-12);
        assert!(e.at(100_000) < 0.0500001);
        assert_eq!(e.at(10_000_000), 0.05);
    }

    #[test]
    fn ape_x_spreads_from_base_to_base_to_the_eighth() {
        assert_eq!(ape_x_epsilon(0.4, 0, 8), 0.4);
        assert!((ape_x_epsilon(0.4, 7, 8) - 0.4f64.powi(8)).abs() < 1e-12);
        assert_eq!(ape_x_epsilon(0.4, 0, 1), 0.4);
    }
}
