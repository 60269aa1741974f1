//! The learner: the paper's DQN (online and target networks, Adam, weight broadcasts every 256
//! updates, checkpoints), fed by any [`source::SampleSource`].
//!
//! - [`dqn`]: the update, pure (no zenoh, no files but its checkpoint folder); its arithmetic,
//!   written out on plain buffers, is `mlp`.
//! - [`source`]: where batches come from; [`source::RemoteReplay`] is the replay service.
//! - [`checkpoint`]: `<run>/learner/checkpoints`, policy folders with the DQN's state beside.
//! - [`service`]: the process's loop and its zenoh traffic.
//!
//! The Q-network and the policy folder are the `latentdrive-policy` crate's.

pub mod checkpoint;
pub mod dqn;
mod mlp;
pub mod service;
pub mod source;
