//! The learner: the paper's DQN in burn (online and target networks, Adam, weight broadcasts
//! every 256 updates, checkpoints), fed by the replay service.

pub mod dqn;
pub mod qnet;
pub mod service;
