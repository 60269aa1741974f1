//! The layout of a run folder (`run.dir`), defined once for every role that writes into it and
//! every command that reads it:
//!
//! ```text
//! <run>/config.toml                 the configuration as given (`train` writes it)
//! <run>/episodes.csv                one row per finished episode (EpisodeSummary)
//! <run>/plots/*.png                 learning curves
//! <run>/logs/<role>-<id>.log        each child process's output; logs/roles.toml their config
//! <run>/learner/metrics.csv         one row per second of learning (LearnerMetrics)
//! <run>/learner/checkpoints/<012 updates>/   a checkpoint: a policy folder and the DQN's state
//! <run>/learner/replay/             the learner's co-located replay table, when it has one
//! <run>/replay/                     the replay service's snapshot and write-ahead log
//! ```
//!
//! The files inside a checkpoint and a policy folder are the `latentdrive-policy` crate's.

use std::path::{Path, PathBuf};

/// The configuration a run was started with.
pub const CONFIG_FILE: &str = "config.toml";
/// Finished episodes, one CSV row each.
pub const EPISODES_FILE: &str = "episodes.csv";
/// The learner's per-second metrics, one CSV row each.
pub const METRICS_FILE: &str = "metrics.csv";

/// `train --eval-episodes`'s greedy evaluation of the final policy, one row per track family:
/// `<run>/final-eval.json`, `.md` and `.png`.
pub const FINAL_EVAL_STEM: &str = "final-eval";

/// The paths of one run folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    pub fn new(root: impl Into<PathBuf>) -> RunDir {
        RunDir { root: root.into() }
    }

    /// The folder itself.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `<run>/config.toml`.
    pub fn config(&self) -> PathBuf {
        self.root.join(CONFIG_FILE)
    }

    /// `<run>/episodes.csv`.
    pub fn episodes(&self) -> PathBuf {
        self.root.join(EPISODES_FILE)
    }

    /// `<run>/final-eval.<ext>` (`json`, `md`, `png`).
    pub fn final_eval(&self, ext: &str) -> PathBuf {
        self.root.join(format!("{FINAL_EVAL_STEM}.{ext}"))
    }

    /// `<run>/plots`.
    pub fn plots(&self) -> PathBuf {
        self.root.join("plots")
    }

    /// `<run>/logs`.
    pub fn logs(&self) -> PathBuf {
        self.root.join("logs")
    }

    /// `<run>/learner`.
    pub fn learner(&self) -> PathBuf {
        self.root.join("learner")
    }

    /// `<run>/learner/metrics.csv`.
    pub fn learner_metrics(&self) -> PathBuf {
        self.learner().join(METRICS_FILE)
    }

    /// `<run>/learner/checkpoints`.
    pub fn checkpoints(&self) -> PathBuf {
        self.learner().join("checkpoints")
    }

    /// The checkpoint folder of `updates` updates: names sort in update order.
    pub fn checkpoint(&self, updates: u64) -> PathBuf {
        self.checkpoints().join(format!("{updates:012}"))
    }

    /// `<run>/learner/replay`: the learner's co-located replay table.
    pub fn colocated_replay(&self) -> PathBuf {
        self.learner().join("replay")
    }

    /// `<run>/replay`: the replay service's table.
    pub fn replay(&self) -> PathBuf {
        self.root.join("replay")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoint_names_sort_in_update_order() {
        let run = RunDir::new("runs/x");
        let (a, b) = (run.checkpoint(5000), run.checkpoint(150_000));
        assert_eq!(a, Path::new("runs/x/learner/checkpoints/000000005000"));
        assert!(a < b);
        assert_eq!(
            run.learner_metrics(),
            Path::new("runs/x/learner/metrics.csv")
        );
        assert_eq!(run.replay(), Path::new("runs/x/replay"));
    }
}
