//! Shared pieces of LatentDrive, where the roles meet: the 13 semantic classes, the one typed
//! configuration, the zenoh keys, the wire format and the JSON messages (statuses included),
//! the run-folder layout, the sequence-number layout, and a small deterministic RNG.

pub mod classes;
pub mod config;
pub mod image;
pub mod keys;
pub mod layout;
pub mod messages;
/// Opening zenoh sessions (feature `net`, on by default; the fuzzer builds without it).
#[cfg(feature = "net")]
pub mod net;
pub mod rng;
pub mod sequence;
pub mod status;
pub mod transition;
pub mod wire;

pub use classes::Class;
pub use rng::Rng;
