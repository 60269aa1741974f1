//! A saved policy is a folder:
//!
//! | file | what |
//! | --- | --- |
//! | [`WEIGHTS_FILE`] `online.safetensors` | the Q-network's weights ([`crate::qnet`]) |
//! | [`CONFIG_FILE`] `config.toml` | the configuration it was trained with (action set, encoder, reward) |
//! | [`STATE_FILE`] `learner_state.json` | [`PolicyState`]: updates, weights version, environment steps |
//!
//! The state file is written last, so a folder that has one is complete. Every file is written
//! atomically: to a temporary file, synced to disk, renamed over the old one, and the folder
//! synced, so a crash leaves either the old file or the new one, never a torn one.
//!
//! The learner's checkpoints (`<run>/learner/checkpoints/<updates>/`, see
//! [`latentdrive_common::layout`]) are policy folders with the DQN's own files beside them;
//! shipped policies (`models/policy-*`) and an experiment's kept policies are the three files
//! alone.

use crate::qnet::{NetShape, QNetError, QPolicy};
use latentdrive_common::config::{Config, ConfigError};
use latentdrive_common::layout::RunDir;
use serde::{Deserialize, Serialize};
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// The Q-network's weights.
pub const WEIGHTS_FILE: &str = "online.safetensors";
/// The configuration the policy was trained with.
pub const CONFIG_FILE: &str = latentdrive_common::layout::CONFIG_FILE;
/// The learner's counters; written last, it marks the folder complete.
pub const STATE_FILE: &str = "learner_state.json";
/// The shipped general driver (one policy for every track family), which `latentdrive eval`
/// evaluates when it is given no policy; relative to the repository root.
pub const GENERAL_POLICY: &str = "models/policy-general";
/// The files of a policy folder, in the order they are written.
pub const FILES: [&str; 3] = [WEIGHTS_FILE, CONFIG_FILE, STATE_FILE];

/// What the learner had done when it saved the policy.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PolicyState {
    /// DQN updates.
    pub updates: u64,
    /// Version of the weights broadcast last (updates / weights period).
    pub weights_version: u64,
    /// Environment steps the replay service had accepted: ε's schedule position.
    pub env_steps: u64,
    /// When it was saved, ms since the Unix epoch.
    pub t_ms: u64,
}

/// Why a policy folder could not be read or written. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: io::Error },
    #[error("{}: {source}", path.display())]
    Config { path: PathBuf, source: ConfigError },
    #[error("{}: {source}", path.display())]
    Weights { path: PathBuf, source: QNetError },
    #[error("{}: {reason}", path.display())]
    State { path: PathBuf, reason: String },
    #[error(
        "{}: neither a policy folder (no {WEIGHTS_FILE}) nor a run folder with a checkpoint under learner/checkpoints",
        path.display()
    )]
    NotFound { path: PathBuf },
}

fn io_error(path: &Path) -> impl FnOnce(io::Error) -> PolicyError + '_ {
    move |source| PolicyError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A loaded policy.
#[derive(Clone, Debug)]
pub struct SavedPolicy {
    /// The policy folder it came from (for a run folder: its newest checkpoint).
    pub dir: PathBuf,
    pub policy: QPolicy,
    /// The configuration it was trained with.
    pub config: Config,
    /// Its state file, when it has one.
    pub state: Option<PolicyState>,
}

/// Whether `dir` holds a complete policy (its state file, written last, is there).
pub fn is_complete(dir: &Path) -> bool {
    dir.join(STATE_FILE).is_file()
}

/// The complete checkpoints of a run, oldest first.
pub fn checkpoints(run: &RunDir) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = fs::read_dir(run.checkpoints())
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_complete(p))
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// The policy folder `path` names: itself when it holds weights, else (a run folder) its newest
/// complete checkpoint.
pub fn resolve(path: &Path) -> Result<PathBuf, PolicyError> {
    if path.join(WEIGHTS_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    checkpoints(&RunDir::new(path))
        .pop()
        .ok_or_else(|| PolicyError::NotFound {
            path: path.to_path_buf(),
        })
}

/// Loads the policy `path` names (see [`resolve`]) with the action set of its own
/// configuration. A folder without `config.toml` takes `fallback`'s; an invalid one is an error.
pub fn load(path: &Path, fallback: &Config) -> Result<SavedPolicy, PolicyError> {
    let dir = resolve(path)?;
    let config_path = dir.join(CONFIG_FILE);
    let config = if config_path.is_file() {
        Config::load(&config_path).map_err(|source| PolicyError::Config {
            path: config_path.clone(),
            source,
        })?
    } else {
        tracing::warn!(path = %config_path.display(), "no configuration beside the policy: using the current one");
        fallback.clone()
    };
    let weights_path = dir.join(WEIGHTS_FILE);
    let bytes = fs::read(&weights_path).map_err(io_error(&weights_path))?;
    let policy = NetShape::new(&config.learner.hidden, config.sim.actions.len())
        .map(|shape| shape.with_previous_action(config.learner.previous_action))
        .and_then(|shape| QPolicy::from_bytes(&bytes, &shape))
        .map_err(|source| PolicyError::Weights {
            path: weights_path,
            source,
        })?;
    let state = read_state(&dir)?;
    Ok(SavedPolicy {
        dir,
        policy,
        config,
        state,
    })
}

/// The state file of `dir`, if it has one.
pub fn read_state(dir: &Path) -> Result<Option<PolicyState>, PolicyError> {
    let path = dir.join(STATE_FILE);
    let bytes = match fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(PolicyError::Io { path, source }),
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| PolicyError::State {
            path,
            reason: format!("invalid state file: {e}"),
        })
}

/// Saves a policy into `dir` (created if needed): weights, configuration, then the state file.
pub fn save(
    dir: &Path,
    weights: &[u8],
    config: &Config,
    state: &PolicyState,
) -> Result<(), PolicyError> {
    fs::create_dir_all(dir).map_err(io_error(dir))?;
    let weights_path = dir.join(WEIGHTS_FILE);
    write_atomic(&weights_path, weights).map_err(io_error(&weights_path))?;
    finish(dir, config, state)
}

/// Writes the configuration and then the state file into `dir`, whose weights are already
/// there (the learner's checkpoints write them with the DQN's files): the folder is complete
/// once this returns.
pub fn finish(dir: &Path, config: &Config, state: &PolicyState) -> Result<(), PolicyError> {
    let config_path = dir.join(CONFIG_FILE);
    write_atomic(&config_path, config.to_toml().as_bytes()).map_err(io_error(&config_path))?;
    let state_path = dir.join(STATE_FILE);
    let text = serde_json::to_vec_pretty(state).map_err(|e| PolicyError::State {
        path: state_path.clone(),
        reason: e.to_string(),
    })?;
    write_atomic(&state_path, &text).map_err(io_error(&state_path))
}

/// Copies the policy files of the folder `from` (a checkpoint, say) into `to`, the state file
/// last, each written atomically: a kept policy without the DQN's target network and optimizer.
pub fn copy(from: &Path, to: &Path) -> Result<(), PolicyError> {
    fs::create_dir_all(to).map_err(io_error(to))?;
    for name in FILES {
        let source = from.join(name);
        let bytes = fs::read(&source).map_err(io_error(&source))?;
        let dest = to.join(name);
        write_atomic(&dest, &bytes).map_err(io_error(&dest))?;
    }
    Ok(())
}

/// Writes `bytes` to `path` so that a crash leaves the old file or the new one: a temporary file
/// beside it, synced to disk, renamed over `path`, then the folder synced (so the rename is on
/// disk too).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    {
        let mut file = File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
    }
    fs::rename(&tmp, path)?;
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    File::open(parent)?.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qnet::{NetShape, QNetwork};

    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> TempDir {
            let dir = std::env::temp_dir().join(format!("ld-policy-{name}-{}", std::process::id()));
            let _ = fs::remove_dir_all(&dir);
            fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = fs::remove_dir_all(&self.0);
        }
    }

    fn state(updates: u64) -> PolicyState {
        PolicyState {
            updates,
            weights_version: updates / 256,
            env_steps: updates,
            t_ms: 1,
        }
    }

    #[test]
    fn a_saved_policy_loads_with_its_own_action_set() {
        let tmp = TempDir::new("save");
        let mut cfg = Config::default();
        cfg.sim.actions = vec![-0.4, -0.2, 0.0, 0.2, 0.4];
        let net = QNetwork::new(
            &NetShape::paper(5).unwrap(),
            &burn::prelude::Device::default(),
        );
        let dir = tmp.0.join("policy");
        save(&dir, &net.to_bytes(), &cfg, &state(512)).unwrap();
        assert!(is_complete(&dir));
        // No temporary file is left behind.
        let mut names: Vec<String> = fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            ["config.toml", "learner_state.json", "online.safetensors"]
        );
        let loaded = load(&dir, &Config::default()).unwrap();
        assert_eq!(loaded.policy.num_actions(), 5);
        assert_eq!(loaded.config, cfg);
        assert_eq!(loaded.state, Some(state(512)));
        let x = vec![0.25f32; 64];
        assert_eq!(
            loaded.policy.q_values(&x, 1),
            QPolicy::new(&net).q_values(&x, 1)
        );
        // A copy loads the same.
        let kept = tmp.0.join("kept");
        copy(&dir, &kept).unwrap();
        assert_eq!(
            load(&kept, &Config::default()).unwrap().state,
            Some(state(512))
        );
    }

    #[test]
    fn a_policy_of_other_widths_loads_with_its_config() {
        let tmp = TempDir::new("wide");
        let mut cfg = Config::default();
        cfg.learner.hidden = vec![128, 64];
        let shape = NetShape::new(&cfg.learner.hidden, 3).unwrap();
        let net = QNetwork::new(&shape, &burn::prelude::Device::default());
        save(&tmp.0, &net.to_bytes(), &cfg, &state(1)).unwrap();
        let loaded = load(&tmp.0, &Config::default()).unwrap();
        let x = vec![0.5f32; 64];
        assert_eq!(
            loaded.policy.q_values(&x, 1),
            QPolicy::new(&net).q_values(&x, 1)
        );
    }

    #[test]
    fn a_run_folder_resolves_to_its_newest_complete_checkpoint() {
        let tmp = TempDir::new("resolve");
        let run = RunDir::new(&tmp.0);
        let cfg = Config::default();
        let bytes = QNetwork::new(
            &NetShape::paper(3).unwrap(),
            &burn::prelude::Device::default(),
        )
        .to_bytes();
        for updates in [5000, 10_000] {
            save(&run.checkpoint(updates), &bytes, &cfg, &state(updates)).unwrap();
        }
        // A newer checkpoint that never got its state file is not complete.
        let torn = run.checkpoint(15_000);
        fs::create_dir_all(&torn).unwrap();
        fs::write(torn.join(WEIGHTS_FILE), &bytes).unwrap();
        assert_eq!(checkpoints(&run).len(), 2);
        assert_eq!(resolve(&tmp.0).unwrap(), run.checkpoint(10_000));
        assert_eq!(load(&tmp.0, &cfg).unwrap().state.unwrap().updates, 10_000);
        let empty = TempDir::new("empty");
        assert!(matches!(
            load(&empty.0, &cfg),
            Err(PolicyError::NotFound { .. })
        ));
    }

    #[test]
    fn broken_files_are_errors_naming_the_file() {
        let tmp = TempDir::new("broken");
        let cfg = Config::default();
        let bytes = QNetwork::new(
            &NetShape::paper(3).unwrap(),
            &burn::prelude::Device::default(),
        )
        .to_bytes();
        save(&tmp.0, &bytes, &cfg, &state(1)).unwrap();
        // Weights of another action count.
        let five = QNetwork::new(
            &NetShape::paper(5).unwrap(),
            &burn::prelude::Device::default(),
        )
        .to_bytes();
        fs::write(tmp.0.join(WEIGHTS_FILE), &five).unwrap();
        let err = load(&tmp.0, &cfg).unwrap_err();
        assert!(matches!(err, PolicyError::Weights { .. }), "{err}");
        assert!(err.to_string().contains(WEIGHTS_FILE), "{err}");
        // Weights of other hidden widths than its config.toml names.
        let wide = NetShape::new(&[128, 128], 3).unwrap();
        let wide = QNetwork::new(&wide, &burn::prelude::Device::default()).to_bytes();
        fs::write(tmp.0.join(WEIGHTS_FILE), &wide).unwrap();
        let err = load(&tmp.0, &cfg).unwrap_err();
        assert!(matches!(err, PolicyError::Weights { .. }), "{err}");
        fs::write(tmp.0.join(WEIGHTS_FILE), &bytes).unwrap();
        fs::write(tmp.0.join(CONFIG_FILE), "[sim]\nspeed = 3\n").unwrap();
        let err = load(&tmp.0, &cfg).unwrap_err();
        assert!(err.to_string().contains(CONFIG_FILE), "{err}");
        fs::remove_file(tmp.0.join(CONFIG_FILE)).unwrap();
        fs::write(tmp.0.join(STATE_FILE), "{").unwrap();
        let err = load(&tmp.0, &cfg).unwrap_err();
        assert!(err.to_string().contains(STATE_FILE), "{err}");
    }
}
