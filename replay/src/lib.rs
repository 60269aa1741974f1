//! The replay-buffer service: a table with Reverb's semantics (capacity with oldest-first
//! removal, uniform or prioritized sampling, a samples-per-insert rate limiter), made durable
//! with a write-ahead log and snapshots, and served over zenoh.

pub mod ingest;
pub mod persist;
pub mod rate_limiter;
/// The zenoh service (feature `service`, on by default; the fuzzer builds without it).
#[cfg(feature = "service")]
pub mod service;
pub mod sum_tree;
pub mod table;
