//! The replay table, with Reverb's semantics: a fixed capacity with the oldest item removed
//! first (FIFO), uniform or prioritized sampling with replacement, and a samples-per-insert rate
//! limiter.

use crate::rate_limiter::RateLimiter;
use crate::sum_tree::SumTree;
use latentdrive_common::Rng;
use latentdrive_common::config::{ConfigError, ReplayConfig};
use latentdrive_common::status::TableStats;
use latentdrive_common::transition::{SampledTransition, Transition};

pub use latentdrive_common::config::MAX_CAPACITY;

fn rate_limiter(cfg: &ReplayConfig) -> RateLimiter {
    match cfg.flat_out() {
        Some((min, max)) => RateLimiter::bounds(min, max, cfg.min_size, cfg.rate_tolerance),
        None => RateLimiter::new(cfg.samples_per_insert, cfg.min_size, cfg.rate_tolerance),
    }
}

/// Why a sample was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SampleError {
    /// The table holds fewer items than the batch, or fewer than the minimum size have been
    /// inserted yet (`need` is then at least the minimum size).
    #[error("too few items: have {have}, need {need}")]
    TooFewItems { have: usize, need: usize },
    /// The learner is ahead of the samples-per-insert pace: wait for inserts.
    #[error("rate limited: the learner is ahead of the samples-per-insert ratio")]
    RateLimited,
}

/// One stored transition with its key and priority.
#[derive(Clone, Debug, PartialEq)]
pub struct Item {
    pub key: u64,
    pub priority: f64,
    pub transition: Transition,
}

/// A table's counters: with its configuration and its items in ring order, everything a
/// checkpointer needs to write it and [`Table::restore`] to rebuild it exactly (the same items
/// at the same ring positions, so that the same random numbers draw the same items).
#[derive(Clone, Debug, PartialEq)]
pub struct Counters {
    /// Seed of the sampling streams.
    pub seed: u64,
    /// Key of the next insert.
    pub next_key: u64,
    /// The rate limiter's items inserted and sampled.
    pub inserts: u64,
    pub samples: u64,
    pub sampled_batches: u64,
    pub evictions: u64,
    pub stale_priority_updates: u64,
    pub non_finite_priorities: u64,
    /// Priority given to new items.
    pub max_priority: f64,
    /// Ring position of the oldest item.
    pub oldest: usize,
}

/// A table state that cannot be restored (a damaged or hand-made snapshot), and why.
#[derive(Debug, thiserror::Error)]
pub enum RestoreError {
    #[error("its configuration is invalid: {0}")]
    Config(#[from] ConfigError),
    #[error("{0}")]
    Inconsistent(String),
}

/// A replay table. Every inserted item gets the next key of a counter that never goes back, so
/// the items held always have consecutive keys, the oldest first.
///
/// Each batch draws from its own random stream, derived from the seed and the batch number, so
/// the whole state (and everything sampled next) is captured by the counters a snapshot stores.
#[derive(Clone, Debug, PartialEq)]
pub struct Table {
    cfg: ReplayConfig,
    seed: u64,
    /// A ring buffer: grows to the capacity, then `oldest` is overwritten and moves on.
    items: Vec<Item>,
    oldest: usize,
    next_key: u64,
    /// `priority^alpha` of each ring position, when prioritized.
    tree: Option<SumTree>,
    max_priority: f64,
    limiter: RateLimiter,
    sampled_batches: u64,
    evictions: u64,
    stale_priority_updates: u64,
    non_finite_priorities: u64,
}

impl Table {
    /// An empty table of `[replay]`, sampling from `cfg.seed`.
    pub fn new(cfg: ReplayConfig) -> Result<Table, ConfigError> {
        cfg.validate()?;
        Ok(Table {
            tree: cfg.prioritized.then(|| SumTree::new(cfg.capacity)),
            limiter: rate_limiter(&cfg),
            seed: cfg.seed,
            cfg,
            items: Vec::new(),
            oldest: 0,
            next_key: 0,
            max_priority: 1.0,
            sampled_batches: 0,
            evictions: 0,
            stale_priority_updates: 0,
            non_finite_priorities: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ReplayConfig {
        &self.cfg
    }

    /// Items held.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether the table holds nothing.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Most items held.
    pub fn capacity(&self) -> usize {
        self.cfg.capacity
    }

    /// The rate limiter's state.
    pub fn rate_limiter(&self) -> &RateLimiter {
        &self.limiter
    }

    /// Inserts a transition with the largest priority seen so far and returns its key, removing
    /// the oldest item if the table is full. Always inserts: whether to hold a batch back for
    /// the rate limiter is the caller's decision ([`Table::can_insert`]).
    pub fn insert(&mut self, transition: Transition) -> u64 {
        let key = self.push(self.max_priority, transition);
        self.limiter.on_insert(1);
        key
    }

    /// Inserts transitions in order (see [`Table::insert`]) and returns their keys.
    pub fn insert_batch(&mut self, transitions: &[Transition]) -> Vec<u64> {
        let keys = transitions
            .iter()
            .map(|t| self.push(self.max_priority, t.clone()))
            .collect();
        self.limiter.on_insert(transitions.len());
        keys
    }

    /// Whether the rate limiter lets `n` more items in now.
    pub fn can_insert(&self, n: usize) -> bool {
        self.limiter.can_insert(n)
    }

    /// Whether [`Table::sample`] of `n` items would succeed now.
    pub fn can_sample(&self, n: usize) -> bool {
        self.check_sample(n).is_ok()
    }

    /// Draws `n` items with replacement.
    ///
    /// Uniform: each item with probability `1 / len` and weight 1. Prioritized: item `i` with
    /// probability `P(i) = p_i^alpha / sum(p^alpha)` and importance-sampling weight
    /// `w_i = (len * P(i))^-beta / max_j w_j` over the batch, which is `(min_j P(j) / P(i))^beta`;
    /// beta grows linearly from `beta_start` to 1 over `beta_steps` batches.
    pub fn sample(&mut self, n: usize) -> Result<Vec<SampledTransition>, SampleError> {
        self.check_sample(n)?;
        let mut rng = Rng::stream(self.seed, self.sampled_batches);
        let batch = match &self.tree {
            None => self.sample_uniform(&mut rng, n),
            Some(tree) => self.sample_prioritized(tree, &mut rng, n),
        };
        self.limiter.on_sample(n);
        self.sampled_batches += 1;
        Ok(batch)
    }

    /// Sets the priority of each `(key, priority)` held to `|priority| + priority_epsilon` and
    /// returns how many were applied. Keys no longer held (removed, or never inserted) and
    /// non-finite priorities are skipped and counted in [`TableStats`]. Priorities are kept in
    /// uniform tables too, where they matter only if the table is later made prioritized.
    pub fn update_priorities(&mut self, updates: &[(u64, f64)]) -> usize {
        let mut applied = 0;
        for &(key, priority) in updates {
            if !priority.is_finite() {
                self.non_finite_priorities += 1;
                continue;
            }
            let Some(position) = self.position(key) else {
                self.stale_priority_updates += 1;
                continue;
            };
            let priority = priority.abs() + self.cfg.priority_epsilon;
            self.set_priority(position, priority);
            self.max_priority = self.max_priority.max(priority);
            applied += 1;
        }
        applied
    }

    /// The priority of `key`, if held.
    pub fn priority(&self, key: u64) -> Option<f64> {
        self.position(key)
            .map(|position| self.items[position].priority)
    }

    /// The items held, oldest first, as `(key, priority, transition)`.
    pub fn items(&self) -> impl Iterator<Item = (u64, f64, &Transition)> + '_ {
        (0..self.items.len())
            .map(|i| &self.items[(self.oldest + i) % self.items.len()])
            .map(|item| (item.key, item.priority, &item.transition))
    }

    /// Importance-sampling exponent of the next batch.
    pub fn beta(&self) -> f64 {
        if self.cfg.beta_steps == 0 {
            return 1.0;
        }
        let progress = (self.sampled_batches as f64 / self.cfg.beta_steps as f64).min(1.0);
        self.cfg.beta_start + (1.0 - self.cfg.beta_start) * progress
    }

    /// Counters for status reports.
    pub fn stats(&self) -> TableStats {
        let oldest_key = (!self.is_empty()).then(|| self.next_key - self.items.len() as u64);
        TableStats {
            size: self.len(),
            capacity: self.capacity(),
            prioritized: self.cfg.prioritized,
            inserts: self.limiter.inserts(),
            samples: self.limiter.samples(),
            sampled_batches: self.sampled_batches,
            evictions: self.evictions,
            oldest_key,
            newest_key: oldest_key.map(|_| self.next_key - 1),
            rate_diff: self.limiter.diff(),
            max_priority: self.max_priority,
            beta: self.beta(),
            stale_priority_updates: self.stale_priority_updates,
            non_finite_priorities: self.non_finite_priorities,
        }
    }

    /// Applies a new configuration, keeping the items (the newest ones, if the capacity
    /// shrinks), their keys and priorities, the seed and every counter. Used when a snapshot
    /// taken under one configuration is restored under another.
    pub fn reconfigure(&mut self, cfg: ReplayConfig) -> Result<(), ConfigError> {
        if cfg == self.cfg {
            return Ok(());
        }
        let mut table = Table::new(cfg)?;
        table.seed = self.seed;
        table.limiter = table
            .limiter
            .with_counts(self.limiter.inserts(), self.limiter.samples());
        // Keys are consecutive: pushing from the oldest's key gives every item its own again.
        table.next_key = self.next_key - self.items.len() as u64;
        table.max_priority = self.max_priority;
        table.sampled_batches = self.sampled_batches;
        table.evictions = self.evictions;
        table.stale_priority_updates = self.stale_priority_updates;
        table.non_finite_priorities = self.non_finite_priorities;
        for (_, priority, transition) in self.items() {
            table.push(priority, transition.clone());
        }
        *self = table;
        Ok(())
    }

    /// The counters, for a checkpointer.
    pub fn counters(&self) -> Counters {
        Counters {
            seed: self.seed,
            next_key: self.next_key,
            inserts: self.limiter.inserts(),
            samples: self.limiter.samples(),
            sampled_batches: self.sampled_batches,
            evictions: self.evictions,
            stale_priority_updates: self.stale_priority_updates,
            non_finite_priorities: self.non_finite_priorities,
            max_priority: self.max_priority,
            oldest: self.oldest,
        }
    }

    /// The items in ring order (position 0 first; the oldest is at [`Counters::oldest`]), for
    /// a checkpointer.
    pub fn ring(&self) -> &[Item] {
        &self.items
    }

    /// Rebuilds a table from what [`Table::config`], [`Table::counters`] and [`Table::ring`]
    /// gave. Anything inconsistent (more items than the capacity or the inserts, a ring that
    /// wraps before it is full, keys out of order, a priority that is not positive) is an
    /// error, never a panic.
    pub fn restore(
        cfg: ReplayConfig,
        counters: Counters,
        ring: Vec<Item>,
    ) -> Result<Table, RestoreError> {
        let mut table = Table::new(cfg)?;
        let c = counters;
        let count = ring.len() as u64;
        if count > table.capacity() as u64 || count > c.inserts || count > c.next_key {
            return Err(RestoreError::Inconsistent(format!(
                "{count} items, beyond the capacity {}, the {} inserts or the next key {}",
                table.capacity(),
                c.inserts,
                c.next_key
            )));
        }
        // The ring wraps only once full.
        if c.oldest != 0 && (ring.len() != table.capacity() || c.oldest >= ring.len()) {
            return Err(RestoreError::Inconsistent(format!(
                "the oldest item at ring position {} of {count}",
                c.oldest
            )));
        }
        positive_priority(c.max_priority)?;
        let first_key = c.next_key - count;
        for (position, item) in ring.iter().enumerate() {
            let expected = first_key + (position as u64 + count - c.oldest as u64) % count;
            if item.key != expected {
                return Err(RestoreError::Inconsistent(format!(
                    "the item at ring position {position} has key {}, expected {expected}",
                    item.key
                )));
            }
            positive_priority(item.priority)?;
        }
        table.seed = c.seed;
        table.limiter = table.limiter.with_counts(c.inserts, c.samples);
        table.sampled_batches = c.sampled_batches;
        table.evictions = c.evictions;
        table.stale_priority_updates = c.stale_priority_updates;
        table.non_finite_priorities = c.non_finite_priorities;
        table.max_priority = c.max_priority;
        table.items = ring;
        for position in 0..table.items.len() {
            table.set_priority(position, table.items[position].priority);
        }
        table.oldest = c.oldest;
        table.next_key = c.next_key;
        Ok(table)
    }

    /// Stores an item with the next key at the next ring position, removing the oldest item if
    /// the table is full, and returns the key.
    fn push(&mut self, priority: f64, transition: Transition) -> u64 {
        let key = self.next_key;
        let item = Item {
            key,
            priority,
            transition,
        };
        let position = if self.items.len() < self.cfg.capacity {
            self.items.push(item);
            self.items.len() - 1
        } else {
            let position = self.oldest;
            self.items[position] = item;
            self.oldest = (position + 1) % self.cfg.capacity;
            self.evictions += 1;
            position
        };
        self.set_priority(position, priority);
        self.next_key = key + 1;
        key
    }

    fn set_priority(&mut self, position: usize, priority: f64) {
        self.items[position].priority = priority;
        if let Some(tree) = &mut self.tree {
            tree.set(position, priority.powf(self.cfg.alpha));
        }
    }

    /// The ring position of `key`, if held.
    fn position(&self, key: u64) -> Option<usize> {
        let oldest_key = self.next_key - self.items.len() as u64;
        (oldest_key..self.next_key)
            .contains(&key)
            .then(|| (self.oldest + (key - oldest_key) as usize) % self.items.len())
    }

    fn check_sample(&self, n: usize) -> Result<(), SampleError> {
        let warming_up = self.limiter.inserts() < self.cfg.min_size as u64;
        if warming_up || self.items.len() < n {
            let need = if warming_up {
                n.max(self.cfg.min_size)
            } else {
                n
            };
            return Err(SampleError::TooFewItems {
                have: self.items.len(),
                need,
            });
        }
        if !self.limiter.can_sample(n) {
            return Err(SampleError::RateLimited);
        }
        Ok(())
    }

    fn sample_uniform(&self, rng: &mut Rng, n: usize) -> Vec<SampledTransition> {
        let probability = 1.0 / self.items.len() as f64;
        (0..n)
            .map(|_| {
                self.sampled(
                    rng.below(self.items.len() as u64) as usize,
                    probability,
                    1.0,
                )
            })
            .collect()
    }

    fn sample_prioritized(
        &self,
        tree: &SumTree,
        rng: &mut Rng,
        n: usize,
    ) -> Vec<SampledTransition> {
        let total = tree.total();
        let picks: Vec<(usize, f64)> = (0..n)
            .map(|_| {
                let position = tree.find(rng.f64() * total);
                (position, tree.get(position) / total)
            })
            .collect();
        let min_probability = picks.iter().map(|&(_, p)| p).fold(f64::INFINITY, f64::min);
        let beta = self.beta();
        picks
            .into_iter()
            .map(|(position, p)| self.sampled(position, p, (min_probability / p).powf(beta) as f32))
            .collect()
    }

    fn sampled(&self, position: usize, probability: f64, weight: f32) -> SampledTransition {
        let item = &self.items[position];
        SampledTransition {
            key: item.key,
            probability,
            weight,
            transition: item.transition.clone(),
        }
    }
}

fn positive_priority(priority: f64) -> Result<f64, RestoreError> {
    if priority.is_finite() && priority > 0.0 {
        Ok(priority)
    } else {
        Err(RestoreError::Inconsistent(format!(
            "priority {priority} is not positive and finite"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table that samples as soon as it holds anything, without a ratio.
    fn open_cfg(capacity: usize) -> ReplayConfig {
        ReplayConfig {
            capacity,
            min_size: 1,
            samples_per_insert: 0.0,
            rate_tolerance: 1.0,
            ..ReplayConfig::default()
        }
    }

    fn seeded(cfg: ReplayConfig, seed: u64) -> ReplayConfig {
        ReplayConfig { seed, ..cfg }
    }

    fn transition(episode: u64) -> Transition {
        let mut t = Transition::zeroed();
        t.episode = episode;
        t.step = episode as u32 * 3;
        t.reward = episode as f32 * 0.5;
        t.state[0] = episode as f32;
        t.next_state[63] = -(episode as f32);
        t
    }

    /// Draws `draws` items in batches as large as the table and counts them by key.
    fn counts_by_key(table: &mut Table, draws: usize) -> std::collections::BTreeMap<u64, u64> {
        let mut counts = std::collections::BTreeMap::new();
        for _ in 0..draws / table.len() {
            for s in table.sample(table.len()).unwrap() {
                *counts.entry(s.key).or_insert(0) += 1;
            }
        }
        counts
    }

    /// Whether `count` out of `draws` is within five standard deviations of probability `p`.
    fn within_five_sigma(count: u64, draws: usize, p: f64) -> bool {
        let expected = draws as f64 * p;
        let sigma = (draws as f64 * p * (1.0 - p)).sqrt();
        (count as f64 - expected).abs() <= 5.0 * sigma + 1.0
    }

    #[test]
    fn capacity_is_never_exceeded_and_the_oldest_goes_first() {
        let capacity = 10;
        let mut table = Table::new(seeded(open_cfg(capacity), 1)).unwrap();
        for i in 0..3 * capacity as u64 {
            assert_eq!(table.insert(transition(i)), i);
            assert!(table.len() <= capacity);
        }
        assert_eq!(table.len(), capacity);
        let keys: Vec<u64> = table.items().map(|(k, _, _)| k).collect();
        let episodes: Vec<u64> = table.items().map(|(_, _, t)| t.episode).collect();
        assert_eq!(keys, (20..30).collect::<Vec<_>>());
        assert_eq!(episodes, (20..30).collect::<Vec<_>>());
        let stats = table.stats();
        assert_eq!(
            (
                stats.evictions,
                stats.inserts,
                stats.oldest_key,
                stats.newest_key
            ),
            (20, 30, Some(20), Some(29))
        );
        let sampled: Vec<u64> = table.sample(10).unwrap().iter().map(|s| s.key).collect();
        assert!(sampled.iter().all(|k| (20..30).contains(k)));
    }

    #[test]
    fn insert_batch_returns_consecutive_keys_and_counts_items() {
        let mut table = Table::new(seeded(open_cfg(4), 1)).unwrap();
        assert_eq!(
            table.insert_batch(&[transition(0), transition(1), transition(2)]),
            vec![0, 1, 2]
        );
        assert_eq!(
            table.insert_batch(&[transition(3), transition(4)]),
            vec![3, 4]
        );
        assert_eq!(table.rate_limiter().inserts(), 5);
        assert_eq!(
            table.items().map(|(k, _, _)| k).collect::<Vec<_>>(),
            vec![1, 2, 3, 4]
        );
    }

    #[test]
    fn uniform_sampling_is_flat() {
        let mut table = Table::new(seeded(open_cfg(8), 2)).unwrap();
        for i in 0..8 {
            table.insert(transition(i));
        }
        // Priorities do not matter to a uniform table.
        table.update_priorities(&[(0, 100.0)]);
        let batch = table.sample(8).unwrap();
        assert!(
            batch
                .iter()
                .all(|s| s.probability == 0.125 && s.weight == 1.0)
        );
        assert!(batch.iter().all(|s| s.transition == transition(s.key)));
        let draws = 100_000;
        let counts = counts_by_key(&mut table, draws);
        assert_eq!(counts.len(), 8);
        for (key, &count) in &counts {
            assert!(
                within_five_sigma(count, draws, 0.125),
                "key {key}: {count} of {draws}"
            );
        }
    }

    #[test]
    fn prioritized_frequencies_follow_p_to_the_alpha() {
        let cfg = ReplayConfig {
            prioritized: true,
            alpha: 0.6,
            ..open_cfg(5)
        };
        let mut table = Table::new(seeded(cfg, 3)).unwrap();
        for i in 0..5 {
            table.insert(transition(i));
        }
        let raw = [1.0, 2.0, 4.0, 8.0, 0.5];
        let updates: Vec<(u64, f64)> = raw
            .iter()
            .enumerate()
            .map(|(k, &p)| (k as u64, p))
            .collect();
        assert_eq!(table.update_priorities(&updates), 5);
        let weights: Vec<f64> = raw.iter().map(|p: &f64| (p + 1e-6).powf(0.6)).collect();
        let total: f64 = weights.iter().sum();
        for s in table.sample(5).unwrap() {
            assert!((s.probability - weights[s.key as usize] / total).abs() < 1e-12);
        }
        let draws = 200_000;
        let counts = counts_by_key(&mut table, draws);
        for (key, &count) in &counts {
            let p = weights[*key as usize] / total;
            assert!(
                within_five_sigma(count, draws, p),
                "key {key}: {count} of {draws}, p = {p:.4}"
            );
        }
        // The frequencies are not those of the raw priorities nor flat: alpha matters.
        assert!(!within_five_sigma(counts[&3], draws, 8.0 / 15.5));
        assert!(!within_five_sigma(counts[&3], draws, 0.2));
    }

    #[test]
    fn importance_weights_match_hand_computation() {
        // 80 items each of priorities 1, 3 and 4 (by key modulo 3): a batch as large as the
        // table then surely holds one of the least likely.
        let cfg = ReplayConfig {
            prioritized: true,
            alpha: 1.0,
            beta_start: 0.5,
            beta_steps: 2,
            ..open_cfg(240)
        };
        let mut table = Table::new(seeded(cfg, 4)).unwrap();
        let raw = [1.0, 3.0, 4.0];
        for i in 0..240 {
            let key = table.insert(transition(i));
            table.update_priorities(&[(key, raw[i as usize % 3])]);
        }
        // P = p / (80 * 8); w_i = (min P / P_i)^beta: 1, (1/3)^beta and (1/4)^beta.
        for (beta, w1, w2) in [
            (0.5, 0.57735, 0.5),
            (0.75, 0.43869, 0.35355),
            (1.0, 1.0 / 3.0, 0.25),
        ] {
            assert!((table.beta() - beta).abs() < 1e-12);
            let batch = table.sample(240).unwrap();
            assert!(
                batch.iter().any(|s| s.key % 3 == 0),
                "one of the least likely items is in the batch"
            );
            for s in &batch {
                let class = s.key as usize % 3;
                let expected = [1.0, w1, w2][class];
                assert!(
                    (s.weight as f64 - expected).abs() < 1e-4,
                    "beta {beta} key {}: {}",
                    s.key,
                    s.weight
                );
                assert!((s.probability - raw[class] / 640.0).abs() < 1e-8);
            }
        }
        assert_eq!(table.beta(), 1.0, "beta stays at 1");
    }

    #[test]
    fn new_items_get_the_largest_priority_seen() {
        let cfg = ReplayConfig {
            prioritized: true,
            ..open_cfg(10)
        };
        let mut table = Table::new(seeded(cfg, 5)).unwrap();
        let first = table.insert(transition(0));
        assert_eq!(table.priority(first), Some(1.0));
        table.update_priorities(&[(first, -5.0)]);
        assert_eq!(table.priority(first), Some(5.0 + 1e-6));
        let second = table.insert(transition(1));
        assert_eq!(table.priority(second), Some(5.0 + 1e-6));
        table.update_priorities(&[(first, 0.0)]);
        assert_eq!(table.insert(transition(2)), 2);
        assert_eq!(
            table.priority(2),
            Some(5.0 + 1e-6),
            "the maximum does not go down"
        );
    }

    #[test]
    fn update_priorities_ignores_evicted_unknown_and_non_finite() {
        let cfg = ReplayConfig {
            prioritized: true,
            ..open_cfg(3)
        };
        let mut table = Table::new(seeded(cfg, 6)).unwrap();
        for i in 0..5 {
            table.insert(transition(i));
        }
        let applied = table.update_priorities(&[
            (0, 7.0),
            (1, 7.0),
            (3, -2.0),
            (99, 7.0),
            (4, f64::NAN),
            (4, f64::INFINITY),
        ]);
        assert_eq!(applied, 1);
        assert_eq!(table.priority(3), Some(2.0 + 1e-6));
        assert_eq!(table.priority(4), Some(1.0));
        assert_eq!(table.priority(0), None);
        let stats = table.stats();
        assert_eq!(
            (stats.stale_priority_updates, stats.non_finite_priorities),
            (3, 2)
        );
        assert_eq!(stats.max_priority, 2.0 + 1e-6);
    }

    #[test]
    fn sampling_waits_for_min_size_and_the_rate_limiter() {
        let cfg = ReplayConfig {
            capacity: 100,
            min_size: 10,
            samples_per_insert: 4.0,
            rate_tolerance: 2.0,
            ..ReplayConfig::default()
        };
        let mut table = Table::new(seeded(cfg, 7)).unwrap();
        for i in 0..9 {
            table.insert(transition(i));
        }
        assert_eq!(
            table.sample(4),
            Err(SampleError::TooFewItems { have: 9, need: 10 })
        );
        table.insert(transition(9));
        assert_eq!(
            table.sample(20),
            Err(SampleError::TooFewItems { have: 10, need: 20 })
        );
        // Two inserts' worth of slack: 8 items, then one insert pays for 4 more.
        assert!(table.can_sample(8));
        assert_eq!(table.sample(8).unwrap().len(), 8);
        assert!(!table.can_sample(1));
        assert_eq!(table.sample(1), Err(SampleError::RateLimited));
        table.insert(transition(10));
        assert!(table.sample(4).is_ok());
        assert_eq!(table.sample(1), Err(SampleError::RateLimited));
        let stats = table.stats();
        assert_eq!(
            (stats.samples, stats.sampled_batches, stats.inserts),
            (12, 2, 11)
        );
        // The learner is two inserts ahead of the pace; inserts may get two ahead of it.
        assert!(table.can_insert(4) && !table.can_insert(5));
    }

    #[test]
    fn restoring_its_parts_gives_an_equal_table() {
        let cfg = ReplayConfig {
            prioritized: true,
            ..open_cfg(6)
        };
        let mut table = Table::new(seeded(cfg, 8)).unwrap();
        for i in 0..9 {
            table.insert(transition(i));
        }
        table.update_priorities(&[(4, 3.0), (7, 0.25), (1, 9.0), (5, f64::NAN)]);
        table.sample(6).unwrap();
        let parts = |t: &Table| (t.config().clone(), t.counters(), t.ring().to_vec());
        let (c, n, r) = parts(&table);
        let mut restored = Table::restore(c, n, r).unwrap();
        assert_eq!(restored, table);
        assert_eq!(restored.stats(), table.stats());
        // The next batches are the same too.
        assert_eq!(restored.sample(6).unwrap(), table.sample(6).unwrap());
        let empty = Table::new(seeded(ReplayConfig::default(), 9)).unwrap();
        let (c, n, r) = parts(&empty);
        assert_eq!(Table::restore(c, n, r).unwrap(), empty);
    }

    #[test]
    fn inconsistent_parts_are_refused() {
        let mut table = Table::new(seeded(open_cfg(4), 10)).unwrap();
        for i in 0..6 {
            table.insert(transition(i));
        }
        let (cfg, counters, ring) = (
            table.config().clone(),
            table.counters(),
            table.ring().to_vec(),
        );
        let restore = |c: Counters, r: Vec<Item>| Table::restore(cfg.clone(), c, r);
        assert!(restore(counters.clone(), ring.clone()).is_ok());
        // More items than inserts, a ring that wraps before it is full, keys out of order, a
        // priority that is not positive, a configuration that is not valid.
        assert!(
            restore(
                Counters {
                    inserts: 3,
                    ..counters.clone()
                },
                ring.clone()
            )
            .is_err()
        );
        assert!(restore(counters.clone(), ring[..3].to_vec()).is_err());
        assert!(
            restore(
                Counters {
                    oldest: 3,
                    ..counters.clone()
                },
                ring.clone()
            )
            .is_err()
        );
        let mut swapped = ring.clone();
        swapped.swap(0, 1);
        assert!(restore(counters.clone(), swapped).is_err());
        let mut negative = ring.clone();
        negative[2].priority = -1.0;
        assert!(restore(counters.clone(), negative).is_err());
        assert!(
            restore(
                Counters {
                    max_priority: f64::NAN,
                    ..counters.clone()
                },
                ring.clone()
            )
            .is_err()
        );
        let bad = ReplayConfig {
            capacity: 0,
            ..cfg.clone()
        };
        assert!(matches!(
            Table::restore(bad, counters, ring),
            Err(RestoreError::Config(_))
        ));
    }

    #[test]
    fn reconfigure_keeps_the_newest_items_keys_and_counters() {
        let mut table = Table::new(seeded(open_cfg(6), 11)).unwrap();
        for i in 0..8 {
            table.insert(transition(i));
        }
        table.update_priorities(&[(7, 4.0)]);
        let cfg = ReplayConfig {
            prioritized: true,
            ..open_cfg(3)
        };
        table.reconfigure(cfg.clone()).unwrap();
        assert_eq!(table.config(), &cfg);
        assert_eq!(
            table
                .items()
                .map(|(k, _, t)| (k, t.episode))
                .collect::<Vec<_>>(),
            vec![(5, 5), (6, 6), (7, 7)]
        );
        assert_eq!(table.priority(7), Some(4.0 + 1e-6));
        let stats = table.stats();
        assert_eq!((stats.inserts, stats.evictions), (8, 2 + 3));
        assert_eq!(table.insert(transition(8)), 8);
        assert!(
            table
                .reconfigure(ReplayConfig { capacity: 0, ..cfg })
                .is_err()
        );
    }

    #[test]
    fn invalid_configs_are_rejected() {
        let bad = [
            ReplayConfig {
                capacity: 0,
                ..ReplayConfig::default()
            },
            ReplayConfig {
                capacity: MAX_CAPACITY + 1,
                ..ReplayConfig::default()
            },
            ReplayConfig {
                alpha: 1.5,
                ..ReplayConfig::default()
            },
            ReplayConfig {
                beta_start: f64::NAN,
                ..ReplayConfig::default()
            },
            ReplayConfig {
                priority_epsilon: 0.0,
                ..ReplayConfig::default()
            },
            ReplayConfig {
                samples_per_insert: -1.0,
                ..ReplayConfig::default()
            },
            ReplayConfig {
                rate_tolerance: 0.5,
                ..ReplayConfig::default()
            },
            ReplayConfig {
                min_size: 0,
                ..ReplayConfig::default()
            },
        ];
        for cfg in bad {
            assert!(Table::new(cfg.clone()).is_err(), "{cfg:?}");
        }
        assert!(ReplayConfig::default().validate().is_ok());
        assert!(open_cfg(1).validate().is_ok());
    }
}
