//! Reverb's `SampleToInsertRatio` rate limiter: it keeps the number of sampled items per
//! inserted item near a target, so that a fast learner cannot overfit a few transitions and fast
//! actors cannot flood a learner that has fallen behind.

use serde::{Deserialize, Serialize};

/// Counts inserted and sampled items and decides whether the next insert or sample may go
/// ahead.
///
/// With `diff = samples_per_insert * inserts - samples`, an insert of `n` items is allowed while
/// `diff + samples_per_insert * n <= max_diff` and a sample of `n` items while
/// `diff - n >= min_diff`, where
/// `min_diff = samples_per_insert * min_size - error_buffer` and
/// `max_diff = samples_per_insert * min_size + error_buffer`. No sample is allowed before
/// `min_size` items have been inserted. Samples are counted in items: a batch of 512 counts 512.
///
/// A `samples_per_insert` of zero turns the ratio off: inserts are always allowed and samples
/// once `min_size` items have been inserted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RateLimiter {
    samples_per_insert: f64,
    min_size: usize,
    error_buffer: f64,
    inserts: u64,
    samples: u64,
}

impl RateLimiter {
    /// A limiter that targets `samples_per_insert` sampled items per inserted item once
    /// `min_size` items have been inserted, and lets the learner lead or lag that pace by
    /// `tolerance_inserts` inserts' worth of samples: `error_buffer = samples_per_insert *
    /// tolerance_inserts`.
    ///
    /// The window between the limits is two tolerances wide; for a learner that samples batches
    /// of `b` items it must hold one insert and one batch, `2 * samples_per_insert *
    /// tolerance_inserts >= samples_per_insert + b`, or inserts and samples can block each
    /// other for good.
    pub fn new(samples_per_insert: f64, min_size: usize, tolerance_inserts: f64) -> Self {
        RateLimiter {
            samples_per_insert,
            min_size,
            error_buffer: samples_per_insert * tolerance_inserts,
            inserts: 0,
            samples: 0,
        }
    }

    /// The same limiter with its counters set, as when restoring a snapshot.
    pub fn with_counts(self, inserts: u64, samples: u64) -> Self {
        RateLimiter {
            inserts,
            samples,
            ..self
        }
    }

    /// Whether the ratio is off (only the minimum size applies).
    pub fn is_off(&self) -> bool {
        self.samples_per_insert == 0.0
    }

    /// Target sampled items per inserted item (0: off).
    pub fn samples_per_insert(&self) -> f64 {
        self.samples_per_insert
    }

    /// Items that must have been inserted before the first sample.
    pub fn min_size(&self) -> usize {
        self.min_size
    }

    /// How far, in sampled items, the sampling may drift from the target pace either way.
    pub fn error_buffer(&self) -> f64 {
        self.error_buffer
    }

    /// Items inserted so far.
    pub fn inserts(&self) -> u64 {
        self.inserts
    }

    /// Items sampled so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// `samples_per_insert * inserts - samples`: how many samples the inserts so far pay for and
    /// have not been spent.
    pub fn diff(&self) -> f64 {
        self.samples_per_insert * self.inserts as f64 - self.samples as f64
    }

    /// Whether `n` more items may be inserted now.
    pub fn can_insert(&self, n: usize) -> bool {
        self.is_off() || self.diff() + self.samples_per_insert * n as f64 <= self.max_diff()
    }

    /// Whether `n` more items may be sampled now (the table checks that it holds `n` items).
    pub fn can_sample(&self, n: usize) -> bool {
        self.inserts >= self.min_size as u64
            && (self.is_off() || self.diff() - n as f64 >= self.min_diff())
    }

    /// Counts `n` inserted items.
    pub fn on_insert(&mut self, n: usize) {
        self.inserts += n as u64;
    }

    /// Counts `n` sampled items.
    pub fn on_sample(&mut self, n: usize) {
        self.samples += n as u64;
    }

    fn min_diff(&self) -> f64 {
        self.samples_per_insert * self.min_size as f64 - self.error_buffer
    }

    fn max_diff(&self) -> f64 {
        self.samples_per_insert * self.min_size as f64 + self.error_buffer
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
