//! The replay table, with Reverb's semantics: a fixed capacity with the oldest item removed
//! first (FIFO), uniform or prioritized sampling with replacement, and a samples-per-insert rate
//! limiter.

use crate::persist::{PersistError, Reader, TRANSITION_BYTES, open_sealed, put_transition, seal};
use crate::rate_limiter::RateLimiter;
use crate::sum_tree::SumTree;
use latentdrive_common::Rng;
use latentdrive_common::transition::{SampledTransition, Transition};
use serde::{Deserialize, Serialize};

/// The largest capacity a table accepts (about 9 GB of transitions).
pub const MAX_CAPACITY: usize = 1 << 24;

/// How a table stores and hands out transitions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TableConfig {
    /// Most items held; beyond it the oldest is removed.
    pub capacity: usize,
    /// Sample in proportion to `priority^alpha` instead of uniformly.
    pub prioritized: bool,
    /// Exponent that turns priorities into sampling weights (0: uniform, 1: proportional).
    pub alpha: f64,
    /// Importance-sampling exponent of the first batch.
    pub beta_start: f64,
    /// Sampled batches over which beta grows linearly from `beta_start` to 1 (0: 1 at once).
    pub beta_steps: u64,
    /// Added to every updated priority so that no item becomes impossible to draw.
    pub priority_epsilon: f64,
    /// Items that must have been inserted before the first sample.
    pub min_size: usize,
    /// Target sampled items per inserted item (0: no ratio, only `min_size`).
    pub samples_per_insert: f64,
    /// How many inserts the learner may lead or lag the target pace by.
    pub rate_tolerance: f64,
}

impl Default for TableConfig {
    fn default() -> Self {
        TableConfig {
            capacity: 7500,
            prioritized: false,
            alpha: 0.6,
            beta_start: 0.4,
            beta_steps: 100_000,
            priority_epsilon: 1e-6,
            min_size: 1000,
            samples_per_insert: 512.0,
            rate_tolerance: 2000.0,
        }
    }
}

/// A table configuration that cannot work, and why.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("invalid replay table config: {field} {reason}")]
pub struct ConfigError {
    /// The offending field.
    pub field: &'static str,
    /// What it must be.
    pub reason: String,
}

impl TableConfig {
    /// Checks the ranges that keep the table sound: a capacity in `1..=MAX_CAPACITY`, `alpha` in
    /// `[0, 1]`, `beta_start` in `[0, 1]`, a positive `priority_epsilon`, a non-negative ratio
    /// and, when the ratio is on, a tolerance of at least one insert (with less, inserts and
    /// samples block each other once the minimum size is reached).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let check = |ok: bool, field: &'static str, reason: &str| {
            if ok {
                Ok(())
            } else {
                Err(ConfigError {
                    field,
                    reason: reason.to_string(),
                })
            }
        };
        check(
            (1..=MAX_CAPACITY).contains(&self.capacity),
            "capacity",
            &format!("must be in 1..={MAX_CAPACITY}, is {}", self.capacity),
        )?;
        check(
            (0.0..=1.0).contains(&self.alpha),
            "alpha",
            &format!("must be in [0, 1], is {}", self.alpha),
        )?;
        check(
            (0.0..=1.0).contains(&self.beta_start),
            "beta_start",
            &format!("must be in [0, 1], is {}", self.beta_start),
        )?;
        check(
            self.priority_epsilon.is_finite() && self.priority_epsilon > 0.0,
            "priority_epsilon",
            &format!("must be positive and finite, is {}", self.priority_epsilon),
        )?;
        check(
            self.samples_per_insert.is_finite() && self.samples_per_insert >= 0.0,
            "samples_per_insert",
            &format!(
                "must be non-negative and finite, is {}",
                self.samples_per_insert
            ),
        )?;
        let min_tolerance = if self.samples_per_insert > 0.0 {
            1.0
        } else {
            0.0
        };
        check(
            self.rate_tolerance.is_finite() && self.rate_tolerance >= min_tolerance,
            "rate_tolerance",
            &format!(
                "must be finite and at least {min_tolerance}, is {}",
                self.rate_tolerance
            ),
        )
    }

    fn rate_limiter(&self) -> RateLimiter {
        RateLimiter::new(self.samples_per_insert, self.min_size, self.rate_tolerance)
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

/// Counters for status reports.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TableStats {
    pub size: usize,
    pub capacity: usize,
    pub prioritized: bool,
    /// Items inserted since the table was created (across restarts).
    pub inserts: u64,
    /// Items sampled, counting every item of every batch.
    pub samples: u64,
    pub sampled_batches: u64,
    /// Items removed to make room.
    pub evictions: u64,
    /// Key of the oldest item held.
    pub oldest_key: Option<u64>,
    /// Key of the newest item held.
    pub newest_key: Option<u64>,
    /// `samples_per_insert * inserts - samples` (see [`RateLimiter::diff`]).
    pub rate_diff: f64,
    /// Priority given to new items: the largest seen so far.
    pub max_priority: f64,
    /// Importance-sampling exponent of the next batch.
    pub beta: f64,
    /// Priority updates for keys no longer (or never) in the table.
    pub stale_priority_updates: u64,
    /// Priority updates refused because the priority was NaN or infinite.
    pub non_finite_priorities: u64,
}

/// One stored transition with its key and priority.
#[derive(Clone, Debug, PartialEq)]
struct Item {
    key: u64,
    priority: f64,
    transition: Transition,
}

/// A replay table. Every inserted item gets the next key of a counter that never goes back, so
/// the items held always have consecutive keys, the oldest first.
///
/// Each batch draws from its own random stream, derived from the seed and the batch number, so
/// the whole state (and everything sampled next) is captured by the counters a snapshot stores.
#[derive(Clone, Debug, PartialEq)]
pub struct Table {
    cfg: TableConfig,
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
    /// An empty table.
    pub fn new(cfg: TableConfig, seed: u64) -> Result<Table, ConfigError> {
        cfg.validate()?;
        Ok(Table {
            tree: cfg.prioritized.then(|| SumTree::new(cfg.capacity)),
            limiter: cfg.rate_limiter(),
            cfg,
            seed,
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
    pub fn config(&self) -> &TableConfig {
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
    /// shrinks), their keys and priorities, and every counter. Used when a snapshot taken under
    /// one configuration is restored under another.
    pub fn reconfigure(&mut self, cfg: TableConfig) -> Result<(), ConfigError> {
        if cfg == self.cfg {
            return Ok(());
        }
        let mut table = Table::new(cfg, self.seed)?;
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

    /// The whole state as a versioned, checksummed binary snapshot (see [`Table::from_bytes`]).
    pub fn to_bytes(&self) -> Vec<u8> {
        let cfg = &self.cfg;
        let mut body = Vec::with_capacity(128 + self.items.len() * (16 + TRANSITION_BYTES));
        body.extend_from_slice(&(cfg.capacity as u64).to_le_bytes());
        body.push(cfg.prioritized as u8);
        body.extend_from_slice(&cfg.alpha.to_le_bytes());
        body.extend_from_slice(&cfg.beta_start.to_le_bytes());
        body.extend_from_slice(&cfg.beta_steps.to_le_bytes());
        body.extend_from_slice(&cfg.priority_epsilon.to_le_bytes());
        body.extend_from_slice(&(cfg.min_size as u64).to_le_bytes());
        body.extend_from_slice(&cfg.samples_per_insert.to_le_bytes());
        body.extend_from_slice(&cfg.rate_tolerance.to_le_bytes());
        for counter in [
            self.seed,
            self.next_key,
            self.limiter.inserts(),
            self.limiter.samples(),
            self.sampled_batches,
            self.evictions,
            self.stale_priority_updates,
            self.non_finite_priorities,
        ] {
            body.extend_from_slice(&counter.to_le_bytes());
        }
        body.extend_from_slice(&self.max_priority.to_le_bytes());
        // In ring order, with the position of the oldest, so that the restored table maps the
        // same random numbers to the same items.
        body.extend_from_slice(&(self.oldest as u64).to_le_bytes());
        body.extend_from_slice(&(self.items.len() as u64).to_le_bytes());
        for item in &self.items {
            body.extend_from_slice(&item.key.to_le_bytes());
            body.extend_from_slice(&item.priority.to_le_bytes());
            put_transition(&mut body, &item.transition);
        }
        seal(TABLE_MAGIC, TABLE_VERSION, &body)
    }

    /// Restores a table from [`Table::to_bytes`]. Truncated, corrupted or inconsistent input is
    /// an error, never a panic.
    pub fn from_bytes(bytes: &[u8]) -> Result<Table, PersistError> {
        let mut r = Reader::new(open_sealed(
            bytes,
            TABLE_MAGIC,
            TABLE_VERSION,
            "replay table",
        )?);
        let cfg = TableConfig {
            capacity: usize::try_from(r.u64("capacity")?).unwrap_or(usize::MAX),
            prioritized: r.bool("prioritized")?,
            alpha: r.f64("alpha")?,
            beta_start: r.f64("beta_start")?,
            beta_steps: r.u64("beta_steps")?,
            priority_epsilon: r.f64("priority_epsilon")?,
            min_size: usize::try_from(r.u64("min_size")?).unwrap_or(usize::MAX),
            samples_per_insert: r.f64("samples_per_insert")?,
            rate_tolerance: r.f64("rate_tolerance")?,
        };
        let seed = r.u64("seed")?;
        let mut table = Table::new(cfg, seed)
            .map_err(|e| PersistError::Corrupt(format!("snapshot has an {e}")))?;
        let next_key = r.u64("next key")?;
        let inserts = r.u64("inserts")?;
        let samples = r.u64("samples")?;
        table.limiter = table.limiter.with_counts(inserts, samples);
        table.sampled_batches = r.u64("sampled batches")?;
        table.evictions = r.u64("evictions")?;
        table.stale_priority_updates = r.u64("stale priority updates")?;
        table.non_finite_priorities = r.u64("non-finite priorities")?;
        table.max_priority = positive_priority(r.f64("max priority")?)?;
        let oldest = r.u64("oldest position")?;
        let count = r.u64("item count")?;
        if count > table.capacity() as u64 || count > inserts || count > next_key {
            return Err(PersistError::Corrupt(format!(
                "snapshot holds {count} items, beyond its capacity {}, its {inserts} inserts or its next key {next_key}",
                table.capacity()
            )));
        }
        // The ring wraps only once full.
        if oldest != 0 && (count != table.capacity() as u64 || oldest >= count) {
            return Err(PersistError::Corrupt(format!(
                "snapshot's oldest item at position {oldest} of {count}"
            )));
        }
        let first_key = next_key - count;
        for position in 0..count {
            let key = r.u64("item key")?;
            let expected = first_key + (position + count - oldest) % count;
            if key != expected {
                return Err(PersistError::Corrupt(format!(
                    "snapshot item at position {position} has key {key}, expected {expected}"
                )));
            }
            let priority = positive_priority(r.f64("item priority")?)?;
            let transition = r.transition()?;
            table.items.push(Item {
                key,
                priority,
                transition,
            });
            table.set_priority(position as usize, priority);
        }
        table.oldest = oldest as usize;
        table.next_key = next_key;
        r.finish("replay table")?;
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

const TABLE_MAGIC: &[u8; 8] = b"LDRTABLE";
const TABLE_VERSION: u32 = 1;

fn positive_priority(priority: f64) -> Result<f64, PersistError> {
    if priority.is_finite() && priority > 0.0 {
        Ok(priority)
    } else {
        Err(PersistError::Corrupt(format!(
            "snapshot has priority {priority}, not positive and finite"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table that samples as soon as it holds anything, without a ratio.
    fn open_cfg(capacity: usize) -> TableConfig {
        TableConfig {
            capacity,
            min_size: 0,
            samples_per_insert: 0.0,
            rate_tolerance: 0.0,
            ..TableConfig::default()
        }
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
        let mut table = Table::new(open_cfg(capacity), 1).unwrap();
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
        let mut table = Table::new(open_cfg(4), 1).unwrap();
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
        let mut table = Table::new(open_cfg(8), 2).unwrap();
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
        let cfg = TableConfig {
            prioritized: true,
            alpha: 0.6,
            ..open_cfg(5)
        };
        let mut table = Table::new(cfg, 3).unwrap();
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
        let cfg = TableConfig {
            prioritized: true,
            alpha: 1.0,
            beta_start: 0.5,
            beta_steps: 2,
            ..open_cfg(240)
        };
        let mut table = Table::new(cfg, 4).unwrap();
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
        let cfg = TableConfig {
            prioritized: true,
            ..open_cfg(10)
        };
        let mut table = Table::new(cfg, 5).unwrap();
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
        let cfg = TableConfig {
            prioritized: true,
            ..open_cfg(3)
        };
        let mut table = Table::new(cfg, 6).unwrap();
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
        let cfg = TableConfig {
            capacity: 100,
            min_size: 10,
            samples_per_insert: 4.0,
            rate_tolerance: 2.0,
            ..TableConfig::default()
        };
        let mut table = Table::new(cfg, 7).unwrap();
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
    fn snapshot_round_trip_gives_an_equal_table() {
        let cfg = TableConfig {
            prioritized: true,
            ..open_cfg(6)
        };
        let mut table = Table::new(cfg, 8).unwrap();
        for i in 0..9 {
            table.insert(transition(i));
        }
        table.update_priorities(&[(4, 3.0), (7, 0.25), (1, 9.0), (5, f64::NAN)]);
        table.sample(6).unwrap();
        let restored = Table::from_bytes(&table.to_bytes()).unwrap();
        assert_eq!(restored, table);
        assert_eq!(restored.stats(), table.stats());
        // The next batches are the same too.
        let mut restored = restored;
        assert_eq!(restored.sample(6).unwrap(), table.sample(6).unwrap());
        let empty = Table::new(TableConfig::default(), 9).unwrap();
        assert_eq!(Table::from_bytes(&empty.to_bytes()).unwrap(), empty);
    }

    #[test]
    fn garbage_and_truncated_snapshots_are_rejected() {
        let mut table = Table::new(open_cfg(4), 10).unwrap();
        for i in 0..6 {
            table.insert(transition(i));
        }
        let bytes = table.to_bytes();
        assert!(Table::from_bytes(&[]).is_err());
        assert!(Table::from_bytes(b"definitely not a replay table").is_err());
        let mut rng = Rng::new(1);
        let noise: Vec<u8> = (0..bytes.len()).map(|_| rng.next_u64() as u8).collect();
        assert!(Table::from_bytes(&noise).is_err());
        for len in (0..bytes.len()).step_by(7).chain([bytes.len() - 1]) {
            assert!(
                Table::from_bytes(&bytes[..len]).is_err(),
                "truncated to {len} bytes"
            );
        }
        for i in (0..bytes.len()).step_by(13) {
            let mut flipped = bytes.clone();
            flipped[i] ^= 0x10;
            assert!(Table::from_bytes(&flipped).is_err(), "byte {i} flipped");
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(Table::from_bytes(&longer).is_err(), "trailing bytes");
        let mut newer = bytes.clone();
        newer[8] = 2;
        assert!(matches!(
            Table::from_bytes(&newer),
            Err(PersistError::UnsupportedVersion { found: 2, .. })
        ));
    }

    #[test]
    fn reconfigure_keeps_the_newest_items_keys_and_counters() {
        let mut table = Table::new(open_cfg(6), 11).unwrap();
        for i in 0..8 {
            table.insert(transition(i));
        }
        table.update_priorities(&[(7, 4.0)]);
        let cfg = TableConfig {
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
                .reconfigure(TableConfig { capacity: 0, ..cfg })
                .is_err()
        );
    }

    #[test]
    fn invalid_configs_are_rejected() {
        let bad = [
            TableConfig {
                capacity: 0,
                ..TableConfig::default()
            },
            TableConfig {
                capacity: MAX_CAPACITY + 1,
                ..TableConfig::default()
            },
            TableConfig {
                alpha: 1.5,
                ..TableConfig::default()
            },
            TableConfig {
                beta_start: f64::NAN,
                ..TableConfig::default()
            },
            TableConfig {
                priority_epsilon: 0.0,
                ..TableConfig::default()
            },
            TableConfig {
                samples_per_insert: -1.0,
                ..TableConfig::default()
            },
            TableConfig {
                rate_tolerance: 0.5,
                ..TableConfig::default()
            },
        ];
        for cfg in bad {
            assert!(Table::new(cfg.clone(), 0).is_err(), "{cfg:?}");
        }
        assert!(TableConfig::default().validate().is_ok());
        assert!(open_cfg(1).validate().is_ok());
    }
}
