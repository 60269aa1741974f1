//! The actor service: vectorised environments, the semantic encoder, ε-greedy action
//! selection over the newest Q-network weights, and transitions published over zenoh.
//!
//! - [`explore`]: the paper's linear ε decay and Ape-X's per-actor ε.
//! - [`nstep`]: n-step returns.
//! - [`service`]: the process's loop and its zenoh traffic.

pub mod eval;
pub mod explore;
pub mod novelty;
pub mod nstep;
pub mod service;
