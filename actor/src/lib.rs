//! The actor: vectorised environments, the semantic encoder, ε-greedy action selection over the
//! newest Q-network weights, and transitions published over zenoh.
//!
//! - [`agent`]: the decision loop's pure core (ε-greedy choice, transitions, n-step, episode
//!   bookkeeping), shared with evaluation.
//! - [`outbox`]: messages numbered and held until delivered (at least once: acknowledged,
//!   resent, within a window).
//! - [`explore`]: the paper's linear ε decay and Ape-X's per-actor ε.
//! - [`nstep`]: n-step returns. [`novelty`]: the count-based exploration bonus.
//! - [`eval`]: greedy evaluation of a policy.
//! - [`world`]: the environments and the encoder, with the step's buffers.
//! - [`service`]: the process's loop and its zenoh traffic.
//!
//! The Q-network comes from the `latentdrive-policy` crate; the actor never links the learner
//! or the replay service.

pub mod agent;
pub mod eval;
pub mod explore;
pub mod novelty;
pub mod nstep;
pub mod outbox;
pub mod service;
pub mod world;
