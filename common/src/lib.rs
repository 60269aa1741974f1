//! Shared pieces of LatentDrive: the 13 semantic classes with their stable ids, the typed
//! configuration and a small deterministic random number generator.

pub mod classes;
pub mod config;
pub mod image;
pub mod keys;
pub mod messages;
pub mod net;
pub mod rng;
pub mod transition;
pub mod wire;

pub use classes::Class;
pub use rng::Rng;
