//! Reverb's `SampleToInsertRatio` rate limiter, and a flat-out mode beside it.
//!
//! - **Ratio** (`replay.samples_per_insert`): keeps the number of sampled items per inserted
//!   item near a target, so that a fast learner cannot overfit a few transitions and fast actors
//!   cannot flood a learner that has fallen behind. The learner's speed then sets the actors'
//!   pace: one learner serves `updates/s × batch / samples_per_insert` environment steps per
//!   second, however many actors there are.
//! - **Bounds** (`replay.samples_per_insert_bounds = [min, max]`, Ape-X's flat-out learner):
//!   the learner samples as fast as it can and the actors insert as fast as they can, and the
//!   limiter steps in only when the ratio over the last `rate_tolerance` inserts would leave
//!   `[min, max]`: above `max` the learner waits for new data (it would overfit), below `min`
//!   the actors wait (the table would churn past a learner that stopped or fell behind). More
//!   actors then lower the ratio instead of waiting, down to `min`.

use serde::{Deserialize, Serialize};

/// What the limiter holds the ratio to.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Mode {
    /// No ratio: inserts are always allowed, samples once `min_size` items have been inserted.
    Off,
    /// `samples_per_insert` sampled items per inserted item, within `error_buffer` samples.
    Ratio {
        samples_per_insert: f64,
        error_buffer: f64,
    },
    /// Between `min` and `max` sampled items per inserted item, over a window of the limiter's
    /// tolerance in inserts.
    Bounds { min: f64, max: f64 },
}

/// Counts inserted and sampled items and decides whether the next insert or sample may go
/// ahead.
///
/// **Ratio.** With `diff = samples_per_insert * inserts - samples`, an insert of `n` items is
/// allowed while `diff + samples_per_insert * n <= max_diff` and a sample of `n` items while
/// `diff - n >= min_diff`, where
/// `min_diff = samples_per_insert * min_size - error_buffer` and
/// `max_diff = samples_per_insert * min_size + error_buffer`. No sample is allowed before
/// `min_size` items have been inserted. Samples are counted in items: a batch of 512 counts 512.
///
/// **Bounds.** Two credits, both counted from the `min_size`-th insert and capped at the
/// tolerance `T` (in inserts), so that neither side can bank credit for later: the sample credit
/// gains `max` per inserted item and loses one per sampled item, and a sample of `n` needs it to
/// stay at or above `-max·T`; the insert credit gains `1/min` per sampled item and loses one per
/// inserted item, and an insert of `n` needs it to stay at or above `-T`. So the learner never
/// gets more than `2·max·T` samples ahead of `max` per insert, and actors never more than `2·T`
/// inserts ahead of `min`: a learner that stops lets at most `2·T` more items in. Deadlock-free
/// under the same condition as the ratio mode with `max` for the ratio (`x + max·y` never falls
/// below zero, `x`, `y` being the credits; it would have to for both sides to wait).
///
/// A restored limiter ([`RateLimiter::with_counts`]) keeps its counters and starts its bounds'
/// credits afresh at zero.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RateLimiter {
    mode: Mode,
    min_size: usize,
    tolerance: f64,
    inserts: u64,
    samples: u64,
    /// Bounds: samples still allowed before the ratio passes `max` (down to `-max·T`).
    sample_credit: f64,
    /// Bounds: inserts still allowed before the ratio passes `min` (down to `-T`).
    insert_credit: f64,
}

impl RateLimiter {
    /// A limiter that targets `samples_per_insert` sampled items per inserted item once
    /// `min_size` items have been inserted (0: off), and lets the learner lead or lag that pace
    /// by `tolerance_inserts` inserts' worth of samples: `error_buffer = samples_per_insert *
    /// tolerance_inserts`.
    ///
    /// The window between the limits is two tolerances wide; for a learner that samples batches
    /// of `b` items it must hold one insert and one batch, `2 * samples_per_insert *
    /// tolerance_inserts >= samples_per_insert + b`, or inserts and samples can block each
    /// other for good.
    pub fn new(samples_per_insert: f64, min_size: usize, tolerance_inserts: f64) -> Self {
        let mode = if samples_per_insert == 0.0 {
            Mode::Off
        } else {
            Mode::Ratio {
                samples_per_insert,
                error_buffer: samples_per_insert * tolerance_inserts,
            }
        };
        Self::with_mode(mode, min_size, tolerance_inserts)
    }

    /// A flat-out limiter: samples per insert held between `min` and `max` (`0 <= min <= max`,
    /// `max > 0`) over a window of `tolerance_inserts`. The window must hold one insert of `n`
    /// and one batch of `b`: `2 * max * tolerance_inserts >= max * n + b`.
    pub fn bounds(min: f64, max: f64, min_size: usize, tolerance_inserts: f64) -> Self {
        Self::with_mode(Mode::Bounds { min, max }, min_size, tolerance_inserts)
    }

    fn with_mode(mode: Mode, min_size: usize, tolerance: f64) -> Self {
        RateLimiter {
            mode,
            min_size,
            tolerance,
            inserts: 0,
            samples: 0,
            sample_credit: 0.0,
            insert_credit: 0.0,
        }
    }

    /// The same limiter with its counters set, as when restoring a snapshot (the bounds'
    /// credits start afresh).
    pub fn with_counts(self, inserts: u64, samples: u64) -> Self {
        RateLimiter {
            inserts,
            samples,
            sample_credit: 0.0,
            insert_credit: 0.0,
            ..self
        }
    }

    /// What it holds the ratio to.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Whether the ratio is off (only the minimum size applies).
    pub fn is_off(&self) -> bool {
        self.mode == Mode::Off
    }

    /// Target sampled items per inserted item (0: off; bounds: the upper bound).
    pub fn samples_per_insert(&self) -> f64 {
        match self.mode {
            Mode::Off => 0.0,
            Mode::Ratio {
                samples_per_insert, ..
            } => samples_per_insert,
            Mode::Bounds { max, .. } => max,
        }
    }

    /// Items that must have been inserted before the first sample.
    pub fn min_size(&self) -> usize {
        self.min_size
    }

    /// How far, in sampled items, the sampling may drift from the target pace either way (the
    /// bounds: from `max` per insert).
    pub fn error_buffer(&self) -> f64 {
        match self.mode {
            Mode::Off => 0.0,
            Mode::Ratio { error_buffer, .. } => error_buffer,
            Mode::Bounds { max, .. } => max * self.tolerance,
        }
    }

    /// Items inserted so far.
    pub fn inserts(&self) -> u64 {
        self.inserts
    }

    /// Items sampled so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Ratio: `samples_per_insert * inserts - samples`, how many samples the inserts so far pay
    /// for and have not been spent. Bounds: the sample credit, how many more samples the
    /// upper bound allows before the learner waits (below zero: into the tolerance).
    pub fn diff(&self) -> f64 {
        match self.mode {
            Mode::Off => 0.0,
            Mode::Ratio {
                samples_per_insert, ..
            } => samples_per_insert * self.inserts as f64 - self.samples as f64,
            Mode::Bounds { .. } => self.sample_credit,
        }
    }

    /// Whether `n` more items may be inserted now.
    pub fn can_insert(&self, n: usize) -> bool {
        match self.mode {
            Mode::Off => true,
            Mode::Ratio {
                samples_per_insert,
                error_buffer,
            } => {
                let max_diff = samples_per_insert * self.min_size as f64 + error_buffer;
                self.diff() + samples_per_insert * n as f64 <= max_diff
            }
            Mode::Bounds { min, .. } => {
                min == 0.0 || self.insert_credit - self.counted(n) as f64 >= -self.tolerance
            }
        }
    }

    /// Whether `n` more items may be sampled now (the table checks that it holds `n` items).
    pub fn can_sample(&self, n: usize) -> bool {
        if self.inserts < self.min_size as u64 {
            return false;
        }
        match self.mode {
            Mode::Off => true,
            Mode::Ratio {
                samples_per_insert,
                error_buffer,
            } => {
                let min_diff = samples_per_insert * self.min_size as f64 - error_buffer;
                self.diff() - n as f64 >= min_diff
            }
            Mode::Bounds { max, .. } => self.sample_credit - n as f64 >= -max * self.tolerance,
        }
    }

    /// Counts `n` inserted items.
    pub fn on_insert(&mut self, n: usize) {
        if let Mode::Bounds { max, .. } = self.mode {
            let counted = self.counted(n) as f64;
            self.sample_credit = (self.sample_credit + max * counted).min(max * self.tolerance);
            self.insert_credit -= counted;
        }
        self.inserts += n as u64;
    }

    /// Counts `n` sampled items.
    pub fn on_sample(&mut self, n: usize) {
        if let Mode::Bounds { min, .. } = self.mode {
            self.sample_credit -= n as f64;
            if min > 0.0 {
                self.insert_credit = (self.insert_credit + n as f64 / min).min(self.tolerance);
            }
        }
        self.samples += n as u64;
    }

    /// Of `n` items inserted now, those the bounds' credits count: every item once `min_size`
    /// have been inserted; of the insert that reaches `min_size`, those after it, at most the
    /// tolerance (before it nothing can be sampled, so there is no ratio to keep, and that
    /// insert must go through whatever its size).
    fn counted(&self, n: usize) -> u64 {
        let min_size = self.min_size as u64;
        if self.inserts >= min_size {
            return n as u64;
        }
        let after = (self.inserts + n as u64).saturating_sub(min_size);
        after.min(self.tolerance as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BATCH: usize = 512;

    /// One insert pays for one batch; sampling starts after 100 inserts; 10 inserts of slack.
    fn limiter() -> RateLimiter {
        RateLimiter::new(BATCH as f64, 100, 10.0)
    }

    fn insert(l: &mut RateLimiter, n: usize) {
        for _ in 0..n {
            assert!(l.can_insert(1), "insert refused at {} inserts", l.inserts());
            l.on_insert(1);
        }
    }

    /// Samples batches until refused; returns how many went through.
    fn sample_until_refused(l: &mut RateLimiter) -> usize {
        let mut batches = 0;
        while l.can_sample(BATCH) {
            l.on_sample(BATCH);
            batches += 1;
            assert!(batches < 10_000, "never refused");
        }
        batches
    }

    #[test]
    fn refuses_sampling_before_min_size() {
        let mut l = limiter();
        insert(&mut l, 99);
        assert!(!l.can_sample(1));
        assert!(!l.can_sample(BATCH));
        insert(&mut l, 1);
        assert!(l.can_sample(BATCH));
    }

    #[test]
    fn releases_tolerance_batches_then_one_per_insert() {
        let mut l = limiter();
        insert(&mut l, 100);
        assert_eq!(sample_until_refused(&mut l), 10);
        assert_eq!(l.samples(), 10 * BATCH as u64);
        for _ in 0..5 {
            insert(&mut l, 1);
            assert_eq!(sample_until_refused(&mut l), 1);
        }
    }

    #[test]
    fn refuses_inserts_when_too_far_ahead_until_a_sample() {
        let mut l = limiter();
        insert(&mut l, 110);
        assert!(!l.can_insert(1), "10 inserts ahead of the learner's pace");
        assert!(l.can_sample(BATCH));
        l.on_sample(BATCH);
        assert!(l.can_insert(1));
        l.on_insert(1);
        assert!(!l.can_insert(1));
        // Half a batch pays for half an insert: not enough for a whole one.
        l.on_sample(BATCH / 2);
        assert!(!l.can_insert(1));
        l.on_sample(BATCH / 2);
        assert!(l.can_insert(1));
    }

    #[test]
    fn batch_inserts_count_every_item() {
        let mut l = limiter();
        assert!(l.can_insert(110));
        assert!(!l.can_insert(111));
        l.on_insert(100);
        assert!(l.can_insert(10));
        assert!(!l.can_insert(11));
    }

    #[test]
    fn off_mode_never_blocks_after_min_size() {
        let mut l = RateLimiter::new(0.0, 100, 10.0);
        assert!(l.is_off());
        assert!(l.can_insert(1_000_000));
        l.on_insert(99);
        assert!(!l.can_sample(BATCH));
        l.on_insert(1);
        for _ in 0..1000 {
            assert!(l.can_sample(BATCH));
            l.on_sample(BATCH);
        }
        assert!(l.can_insert(1_000_000));
    }

    /// The flat-out limiter of the tests: between 8 and 512 samples per insert, sampling from
    /// 100 inserts on, a window of 100 inserts.
    fn bounds() -> RateLimiter {
        RateLimiter::bounds(8.0, BATCH as f64, 100, 100.0)
    }

    /// Runs `steps` rounds in which the actors try to insert `inserts_per_round` items (in
    /// inserts of one) and the learner to sample `batches_per_round` batches; returns the items
    /// inserted and sampled after the warm-up (what the ratio is measured on).
    fn rounds(
        l: &mut RateLimiter,
        steps: usize,
        inserts_per_round: usize,
        batches_per_round: usize,
    ) -> (u64, u64) {
        let (i0, s0) = (l.inserts(), l.samples());
        for _ in 0..steps {
            for _ in 0..inserts_per_round {
                if l.can_insert(1) {
                    l.on_insert(1);
                }
            }
            for _ in 0..batches_per_round {
                if l.can_sample(BATCH) {
                    l.on_sample(BATCH);
                }
            }
        }
        (l.inserts() - i0, l.samples() - s0)
    }

    #[test]
    fn bounds_let_a_learner_faster_than_the_actors_sample_up_to_the_upper_bound_only() {
        let mut l = bounds();
        insert(&mut l, 100);
        // The learner would take 4 batches per insert; it gets one (512 per insert).
        let (i, s) = rounds(&mut l, 10_000, 1, 4);
        assert_eq!(i, 10_000, "no insert may wait: the learner is ahead");
        let ratio = s as f64 / i as f64;
        assert!(
            (ratio - 512.0).abs() * i as f64 <= 2.0 * 512.0 * 100.0 + 512.0,
            "ratio {ratio}"
        );
    }

    #[test]
    fn bounds_let_actors_faster_than_the_learner_insert_down_to_the_lower_bound_only() {
        let mut l = bounds();
        insert(&mut l, 100);
        // 200 inserts offered per batch the learner can take: the bound lets 64 through.
        let (i, s) = rounds(&mut l, 2_000, 200, 1);
        assert_eq!(
            s,
            2_000 * BATCH as u64,
            "no batch may wait: the actors are ahead"
        );
        let ratio = s as f64 / i as f64;
        assert!(
            (ratio - 8.0).abs() * i as f64 <= 2.0 * 8.0 * 100.0 + 8.0 * 200.0,
            "ratio {ratio}"
        );
    }

    #[test]
    fn between_the_bounds_neither_side_ever_waits() {
        for per_batch in [2, 5, 16, 40, 63] {
            let mut l = bounds();
            insert(&mut l, 100);
            for _ in 0..5_000 {
                for _ in 0..per_batch {
                    assert!(l.can_insert(1), "an insert waited at {per_batch} per batch");
                    l.on_insert(1);
                }
                assert!(
                    l.can_sample(BATCH),
                    "a batch waited at {per_batch} per batch"
                );
                l.on_sample(BATCH);
            }
        }
    }

    #[test]
    fn a_learner_that_stops_lets_at_most_two_tolerances_in_however_far_ahead_it_was() {
        let mut l = bounds();
        insert(&mut l, 100);
        // A long stretch at the upper bound (far above the lower one) banks nothing...
        rounds(&mut l, 10_000, 1, 4);
        // ...so once the learner stops, the actors get at most two tolerances in.
        let (i, _) = rounds(&mut l, 1_000, 64, 0);
        assert!(i <= 200, "{i} inserts past a stopped learner");
        assert!(i >= 100, "{i}: the window is two tolerances wide");
        // One batch pays for 512 / 8 = 64 inserts.
        l.on_sample(BATCH);
        let (i, _) = rounds(&mut l, 1_000, 64, 0);
        assert_eq!(i, 64, "inserts after one batch");
    }

    #[test]
    fn actors_that_stop_let_the_learner_at_most_two_tolerances_of_samples_ahead() {
        let mut l = bounds();
        insert(&mut l, 100);
        rounds(&mut l, 10_000, 200, 1);
        let (_, s) = rounds(&mut l, 1_000, 0, 4);
        assert!(s <= 2 * 512 * 100, "{s} samples with no insert");
    }

    #[test]
    fn bounds_never_block_both_sides() {
        // Any schedule of inserts of up to 64 items and batches of 512, with the window the
        // configuration demands (2·max·T >= max·64 + 512): whenever both would wait, it is a
        // deadlock.
        let mut rng = latentdrive_common::Rng::new(7);
        for case in 0..200 {
            let min = [0.0, 1.0, 8.0, 100.0, 512.0][case % 5];
            let max = 512.0f64.max(min);
            let tolerance = (max * 64.0 + 512.0) / (2.0 * max) + (case / 5) as f64;
            let mut l = RateLimiter::bounds(min, max, 1 + rng.below(300) as usize, tolerance);
            for _ in 0..3_000 {
                let n = 1 + rng.below(64) as usize;
                let (ins, smp) = (l.can_insert(n), l.can_sample(BATCH));
                assert!(ins || smp, "case {case}: both sides wait ({l:?})");
                if ins && (rng.below(2) == 0 || !smp) {
                    l.on_insert(n);
                } else {
                    l.on_sample(BATCH);
                }
            }
        }
    }

    #[test]
    fn bounds_sample_nothing_before_min_size_and_restore_with_fresh_credits() {
        let mut l = bounds();
        insert(&mut l, 99);
        assert!(!l.can_sample(1));
        insert(&mut l, 1);
        assert!(l.can_sample(BATCH));
        l.on_sample(BATCH);
        let restored = l.clone().with_counts(l.inserts(), l.samples());
        assert_eq!((restored.inserts(), restored.samples()), (100, 512));
        assert_eq!(restored.diff(), 0.0);
        assert_eq!(
            restored.mode(),
            Mode::Bounds {
                min: 8.0,
                max: 512.0
            }
        );
    }

    #[test]
    fn counters_survive_serialization() {
        let mut l = limiter();
        l.on_insert(123);
        l.on_sample(4567);
        let json = serde_json::to_string(&l).unwrap();
        let back: RateLimiter = serde_json::from_str(&json).unwrap();
        assert_eq!(back, l);
        assert_eq!(limiter().with_counts(123, 4567), l);
    }
}
