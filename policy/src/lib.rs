//! The control model every role shares: the Q-network ([`qnet`]: its definition, its
//! weights file and the inference-only copy actors act with) and the folder a policy is saved
//! in ([`folder`]: file names, `config.toml`, the state file, loading and saving with atomic
//! writes that reach the disk).
//!
//! The actor, the learner, `eval` and `experiment` all read and write policies through this
//! crate; none of them needs another role's crate for it.

pub mod folder;
pub mod qnet;

pub use folder::{PolicyError, PolicyState, SavedPolicy};
pub use qnet::{NetShape, QNetError, QNetwork, QPolicy};
