//! The learner's checkpoints: `<run>/learner/checkpoints/<updates>/` holds the DQN's files
//! ([`Dqn::save`]: online and target networks, Adam's moments, its state) and the policy
//! folder's configuration and state file (`latentdrive-policy`), the state file last. The
//! newest [`KEEP`] are kept.

use crate::dqn::{Dqn, DqnConfig, DqnError};
use latentdrive_common::config::Config;
use latentdrive_common::layout::RunDir;
use latentdrive_policy::folder::{self, PolicyError, PolicyState};
use std::path::PathBuf;

/// Checkpoints kept per run.
pub const KEEP: usize = 3;

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(transparent)]
    Dqn(#[from] DqnError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{}: a checkpoint without a state file", .0.display())]
    NoState(PathBuf),
}

/// Writes a checkpoint of `dqn` and `state` into the run folder and keeps the newest [`KEEP`].
pub fn save(cfg: &Config, dqn: &Dqn, state: &PolicyState) -> Result<PathBuf, CheckpointError> {
    let run = RunDir::new(&cfg.run.dir);
    let dir = run.checkpoint(state.updates);
    dqn.save(&dir)?;
    // Written last: the state file marks the checkpoint complete.
    folder::finish(&dir, cfg, state)?;
    let all = folder::checkpoints(&run);
    for old in all.iter().take(all.len().saturating_sub(KEEP)) {
        if let Err(e) = std::fs::remove_dir_all(old) {
            tracing::warn!(path = %old.display(), error = %e, "old checkpoint not removed");
        }
    }
    Ok(dir)
}

/// The DQN and state of the run's newest complete checkpoint, if it has one. The
/// hyperparameters are the configuration's (a resumed run may change them); the action count
/// must match.
pub fn load_latest(cfg: &Config) -> Result<Option<(Dqn, PolicyState)>, CheckpointError> {
    let Some(dir) = folder::checkpoints(&RunDir::new(&cfg.run.dir)).pop() else {
        return Ok(None);
    };
    let state = folder::read_state(&dir)?.ok_or_else(|| CheckpointError::NoState(dir.clone()))?;
    let dqn = Dqn::load(&dir, DqnConfig::from_config(cfg))?;
    Ok(Some((dqn, state)))
}
