//! The one LatentDrive configuration: a TOML file whose every key is documented in
//! `config/default.toml`, parsed with unknown keys rejected and validated into typed structs.
//! One module per section: [`sim`](SimConfig), [`actor`](ActorConfig), … beside this one's
//! [`Config`], the whole file.
//!
//! `config/default.toml` is also the one place a default is written: it is compiled in
//! ([`DEFAULT_TOML`]) and must name every key; a user's file is laid over it key by key (a key
//! it does not name is unknown) and the result read into the structs, none of which has a
//! default of its own. `Config::default()` and each section's `default()` are that file's.

mod actor;
mod collect;
mod eval;
mod learner;
mod net;
mod perception;
mod replay;
mod run;
mod sim;

pub use actor::{ActorConfig, Delivery};
pub use collect::CollectConfig;
pub use eval::{EVAL_SEEDS_END, EvalConfig, TRAINING_SEEDS_START};
pub use learner::{LearnerConfig, MAX_HIDDEN_LAYERS, MAX_HIDDEN_WIDTH};
pub use net::{NetConfig, NetMode};
pub use perception::{PerceptionConfig, PerceptionInput};
pub use replay::{MAX_CAPACITY, ReplayConfig};
pub use run::{RunConfig, valid_run_name};
pub use sim::{MAX_ACTIONS, MIN_ACTIONS, RewardKind, SimConfig, TrackKind, Weather};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::LazyLock;

/// `config/default.toml`, compiled in: every key with its default and its comment.
pub const DEFAULT_TOML: &str = include_str!("../../../config/default.toml");

/// [`DEFAULT_TOML`] as a table (what a user's file is laid over) and as a [`Config`].
struct Defaults {
    table: toml::Table,
    config: Config,
}

static DEFAULTS: LazyLock<Defaults> = LazyLock::new(|| {
    // A compiled-in constant, not input: `the_default_file_names_every_key_and_is_valid`
    // checks it, so these cannot fail in a build whose tests pass.
    let table: toml::Table = toml::from_str(DEFAULT_TOML).expect("config/default.toml is TOML");
    let config = Config::deserialize(toml::Value::Table(table.clone()))
        .expect("config/default.toml names every key of every section");
    Defaults { table, config }
});

/// The defaults, read once from [`DEFAULT_TOML`].
fn defaults() -> &'static Config {
    &DEFAULTS.config
}

/// Everything that can go wrong turning a file into a [`Config`].
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid config: {0}")]
    Parse(#[from] toml::de::Error),
    #[error("invalid config: unknown field `{key}`, expected one of {known}")]
    Unknown { key: String, known: String },
    #[error("invalid config: `{key}` is a section ([{key}]), not a value")]
    NotASection { key: String },
    #[error("invalid value for `{key}`: {reason}")]
    Invalid { key: &'static str, reason: String },
}

fn invalid(key: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        reason: reason.into(),
    }
}

/// The whole configuration file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub run: RunConfig,
    pub net: NetConfig,
    pub sim: SimConfig,
    pub actor: ActorConfig,
    pub replay: ReplayConfig,
    pub learner: LearnerConfig,
    pub eval: EvalConfig,
    pub collect: CollectConfig,
    pub perception: PerceptionConfig,
}

impl Default for Config {
    /// `config/default.toml`.
    fn default() -> Config {
        defaults().clone()
    }
}

impl Config {
    /// Parses TOML text, lays it over the defaults and validates the result. Syntax errors
    /// show their line; a wrong type or an unknown key names its key (`sim.dt`).
    pub fn from_toml(text: &str) -> Result<Config, ConfigError> {
        let user: toml::Table = toml::from_str(text)?;
        let mut merged = DEFAULTS.table.clone();
        lay_over(&mut merged, user, "")?;
        let config = Config::deserialize(toml::Value::Table(merged))?;
        config.validate()?;
        Ok(config)
    }

    /// Reads, parses and validates a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Config::from_toml(&text)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.run.validate()?;
        self.net.validate()?;
        self.sim.validate()?;
        self.actor.validate()?;
        self.replay.validate()?;
        self.learner.validate()?;
        self.collect.validate()?;
        self.perception.validate()?;
        self.eval.validate()?;
        self.validate_across_sections()
    }

    /// What no section can check alone: settings that would deadlock the rate limiter or can
    /// never be sampled, and a previous action that n-step transitions do not carry.
    fn validate_across_sections(&self) -> Result<(), ConfigError> {
        let (replay, learner) = (&self.replay, &self.learner);
        if learner.previous_action && self.actor.n_step > 1 {
            return Err(invalid(
                "learner.previous_action",
                format!(
                    "needs one-step transitions (actor.n_step = 1, not {}): a transition \
                     carries the action before its first state, not the one before its last",
                    self.actor.n_step
                ),
            ));
        }
        if learner.batch_size > replay.capacity {
            return Err(invalid(
                "learner.batch_size",
                format!(
                    "{} is larger than replay.capacity ({}): no batch could ever be sampled",
                    learner.batch_size, replay.capacity
                ),
            ));
        }
        // The limiter's window is two tolerances wide; it must hold one published batch of
        // inserts and one sampled batch, or inserts and samples block each other for good.
        let spi = replay.max_samples_per_insert();
        let window = 2.0 * spi * replay.rate_tolerance;
        let needed = spi * self.actor.publish_batch as f64 + learner.batch_size as f64;
        if spi > 0.0 && window < needed {
            return Err(invalid(
                "replay.rate_tolerance",
                format!(
                    "{} inserts leave the rate limiter a window of {window} samples, less than \
                     one published batch (actor.publish_batch = {}, {} samples) and one \
                     learner batch ({}): inserts and samples would block each other; raise it \
                     to at least {}",
                    replay.rate_tolerance,
                    self.actor.publish_batch,
                    spi * self.actor.publish_batch as f64,
                    learner.batch_size,
                    (needed / (2.0 * spi)).ceil()
                ),
            ));
        }
        Ok(())
    }

    /// The configuration as TOML, as printed at start-up and saved with checkpoints: the zenoh
    /// password is left out (blank), never printed or written to disk.
    pub fn to_toml(&self) -> String {
        let mut shown = self.clone();
        shown.net.password.clear();
        toml::to_string_pretty(&shown).unwrap_or_else(|e| format!("# cannot serialize: {e}"))
    }
}

/// Lays `user` over `defaults` key by key: a value replaces the default, a section is laid
/// over the default section; a key the defaults do not have is unknown.
fn lay_over(defaults: &mut toml::Table, user: toml::Table, path: &str) -> Result<(), ConfigError> {
    for (key, value) in user {
        let name = if path.is_empty() {
            key.clone()
        } else {
            format!("{path}.{key}")
        };
        let Some(slot) = defaults.get_mut(&key) else {
            let known: Vec<String> = defaults.keys().map(|k| format!("`{k}`")).collect();
            return Err(ConfigError::Unknown {
                key: name,
                known: known.join(", "),
            });
        };
        match (slot, value) {
            (toml::Value::Table(section), toml::Value::Table(user)) => {
                lay_over(section, user, &name)?
            }
            (toml::Value::Table(_), _) => return Err(ConfigError::NotASection { key: name }),
            (slot, value) => *slot = value,
        }
    }
    Ok(())
}

/// A section read from JSON that an earlier version may have written (a replay snapshot's
/// `[replay]`, a perception checkpoint's `[perception]`): the keys it lacks take their
/// defaults, a key the section does not have is still an error.
pub fn section_from_json<T>(value: serde_json::Value) -> Result<T, serde_json::Error>
where
    T: Default + Serialize + DeserializeOwned,
{
    let mut merged = serde_json::to_value(T::default())?;
    match (merged.as_object_mut(), value) {
        (Some(defaults), serde_json::Value::Object(given)) => defaults.extend(given),
        (_, other) => return serde_json::from_value(other),
    }
    serde_json::from_value(merged)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_file_names_every_key_and_is_valid() {
        // Read with nothing laid under it: a key missing from the file would fail here.
        let strict: Config = toml::from_str(DEFAULT_TOML).expect("every key, nothing unknown");
        strict.validate().expect("the defaults validate");
        assert_eq!(strict, Config::default());
        assert_eq!(Config::from_toml("").unwrap(), strict);
        assert_eq!(Config::from_toml(DEFAULT_TOML).unwrap(), strict);
        // The sections' defaults are the file's, and some of its figures are the paper's.
        assert_eq!(SimConfig::default(), strict.sim);
        assert_eq!(ReplayConfig::default(), strict.replay);
        assert_eq!(LearnerConfig::default(), strict.learner);
        assert_eq!(strict.replay.capacity, 7500);
        assert_eq!(strict.learner.batch_size, 512);
        assert_eq!(strict.learner.gamma, 0.999);
        assert_eq!(strict.sim.actions, vec![-0.4, 0.0, 0.4]);
        // Dropping one key from the file makes it incomplete.
        let without = DEFAULT_TOML.replace("gamma = 0.999\n", "");
        let err = toml::from_str::<Config>(&without).unwrap_err();
        assert!(err.to_string().contains("gamma"), "{err}");
    }

    #[test]
    fn a_file_is_laid_over_the_defaults_key_by_key() {
        let c =
            Config::from_toml("[learner]\nhidden = [32]\n[sim]\nactions = [-1.0, 1.0]\n").unwrap();
        assert_eq!(c.learner.hidden, vec![32]);
        assert_eq!(c.sim.actions, vec![-1.0, 1.0]);
        let mut want = Config::default();
        want.learner.hidden = vec![32];
        want.sim.actions = vec![-1.0, 1.0];
        assert_eq!(c, want);
        let err = Config::from_toml("sim = 3\n").unwrap_err();
        assert!(err.to_string().contains("`sim` is a section"), "{err}");
        let err = Config::from_toml("[sim]\ndt = \"fast\"\n").unwrap_err();
        assert!(err.to_string().contains("sim.dt"), "{err}");
        // Syntax errors keep their line.
        let err = Config::from_toml("[sim]\ndt = = 1\n").unwrap_err();
        assert!(err.to_string().contains("line 2"), "{err}");
    }

    #[test]
    fn a_section_from_older_json_takes_the_defaults_it_lacks() {
        let old = serde_json::json!({ "capacity": 100, "seed": 4 });
        let replay: ReplayConfig = section_from_json(old).unwrap();
        assert_eq!(
            replay,
            ReplayConfig {
                capacity: 100,
                seed: 4,
                ..ReplayConfig::default()
            }
        );
        let unknown = serde_json::json!({ "capacity": 100, "speed": 4 });
        assert!(section_from_json::<ReplayConfig>(unknown).is_err());
        assert!(section_from_json::<ReplayConfig>(serde_json::json!(3)).is_err());
    }

    #[test]
    fn every_shipped_configuration_parses_and_validates() {
        for (name, text) in [
            ("compose.toml", include_str!("../../../config/compose.toml")),
            (
                "encoder-default.toml",
                include_str!("../../../config/encoder-default.toml"),
            ),
            (
                "models/encoder-default/config.toml",
                include_str!("../../../models/encoder-default/config.toml"),
            ),
            (
                "encoder-augmented.toml",
                include_str!("../../../config/encoder-augmented.toml"),
            ),
            (
                "models/encoder-augmented/config.toml",
                include_str!("../../../models/encoder-augmented/config.toml"),
            ),
            (
                "models/policy-paper-right-turn/config.toml",
                include_str!("../../../models/policy-paper-right-turn/config.toml"),
            ),
        ] {
            let c = Config::from_toml(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        let compose = Config::from_toml(include_str!("../../../config/compose.toml")).unwrap();
        assert_eq!(compose.net.mode, NetMode::Client);
        assert_eq!(compose.net.connect, vec!["tcp/router:7447".to_string()]);
        // The compose stack's learner runs flat out (more actors lower the ratio, to 128).
        assert_eq!(compose.replay.flat_out(), Some((128.0, 512.0)));
        let enc = Config::from_toml(include_str!("../../../config/encoder-default.toml")).unwrap();
        assert!(!enc.perception.augment);
        assert_eq!(enc.perception.train_steps, 3000);
        let aug =
            Config::from_toml(include_str!("../../../config/encoder-augmented.toml")).unwrap();
        assert!(aug.perception.augment);
        assert_eq!(aug.perception.train_steps, 2000);
        assert_eq!(aug.perception.learning_rate, 0.0005);
        let low = Config::from_toml(include_str!("../../../config/encoder-lowlight.toml")).unwrap();
        assert_eq!(
            (low.perception.augment_dark, low.perception.augment_streaks),
            (0.3, 0.3)
        );
        assert_eq!(low.perception.train_steps, 3000);
    }

    #[test]
    fn unknown_keys_are_rejected() {
        let err = Config::from_toml("[sim]\nspeed = 3\n").unwrap_err();
        assert!(
            err.to_string()
                .contains("unknown field `sim.speed`, expected one of"),
            "{err}"
        );
        assert!(err.to_string().contains("`target_speed`"), "{err}");
        let err = Config::from_toml("[simulator]\n").unwrap_err();
        assert!(
            err.to_string().contains("unknown field `simulator`"),
            "{err}"
        );
        assert!(err.to_string().contains("`perception`"), "{err}");
    }

    #[test]
    fn bad_values_are_rejected_with_the_key() {
        let err = Config::from_toml("[sim]\nactions = [0.4, 0.0]\n").unwrap_err();
        assert!(err.to_string().contains("sim.actions"), "{err}");
        let err = Config::from_toml("[sim]\ndt = -1.0\n").unwrap_err();
        assert!(err.to_string().contains("sim.dt"), "{err}");
        let err = Config::from_toml("[sim]\ntrack = \"loop\"\n").unwrap_err();
        assert!(err.to_string().contains("unknown variant"), "{err}");
    }

    #[test]
    fn settings_that_would_deadlock_or_never_sample_are_refused() {
        let err = Config::from_toml("[learner]\nbatch_size = 8000\n").unwrap_err();
        assert!(err.to_string().contains("learner.batch_size"), "{err}");
        // One published batch of 64 at 512 samples per insert needs a window of 32 768 + 512
        // samples: a tolerance of 32 inserts (window 32 768) is one short of it.
        let err = Config::from_toml("[replay]\nrate_tolerance = 32.0\n").unwrap_err();
        assert!(err.to_string().contains("replay.rate_tolerance"), "{err}");
        assert!(err.to_string().contains("at least 33"), "{err}");
        assert!(Config::from_toml("[replay]\nrate_tolerance = 33.0\n").is_ok());
        assert!(Config::from_toml("[learner]\nprevious_action = true\n").is_ok());
        // With the limiter off, any tolerance of at least one insert will do.
        assert!(
            Config::from_toml("[replay]\nsamples_per_insert = 0.0\nrate_tolerance = 1.0\n").is_ok()
        );
        for (text, key) in [
            ("[replay]\ncapacity = 20000000\n", "replay.capacity"),
            (
                "[replay]\npriority_epsilon = 0.0\n",
                "replay.priority_epsilon",
            ),
            ("[learner]\nhuber_delta = -1.0\n", "learner.huber_delta"),
            ("[learner]\nthreads = 0\n", "learner.threads"),
            ("[actor]\noutbox_batches = 0\n", "actor.outbox_batches"),
            ("[actor]\nwindow_batches = 0\n", "actor.window_batches"),
            (
                "[actor]\noutbox_batches = 8\nwindow_batches = 9\n",
                "actor.window_batches",
            ),
            ("[actor]\nresend_after_ms = 1\n", "actor.resend_after_ms"),
            ("[actor]\naugment_dark = -0.1\n", "actor.augment_dark"),
            ("[actor]\naugment_streaks = 2.0\n", "actor.augment_streaks"),
            ("[eval]\nepisodes = 0\n", "eval.episodes"),
            // Seeds from 2^62 on would run into the training seeds (from 2^63).
            ("[eval]\nseed = 4611686018427387904\n", "eval.seed"),
            (
                "[perception]\naugment_dark = 1.5\n",
                "perception.augment_dark",
            ),
            (
                "[perception]\naugment = false\naugment_streaks = 0.2\n",
                "perception.augment_streaks",
            ),
            (
                "[learner]\nprevious_action = true\n[actor]\nn_step = 3\n",
                "learner.previous_action",
            ),
        ] {
            let err = Config::from_toml(text).unwrap_err();
            assert!(err.to_string().contains(key), "{text}: {err}");
        }
    }
    #[test]
    fn flat_out_bounds_are_checked_and_their_window_uses_the_upper_bound() {
        let cfg = Config::from_toml("[replay]\nsamples_per_insert_bounds = [8.0, 512.0]\n")
            .expect("the compose setting");
        assert_eq!(cfg.replay.flat_out(), Some((8.0, 512.0)));
        assert_eq!(cfg.replay.max_samples_per_insert(), 512.0);
        assert_eq!(Config::default().replay.flat_out(), None);
        for bad in [
            "[8.0]",
            "[512.0, 8.0]",
            "[-1.0, 8.0]",
            "[0.0, 0.0]",
            "[1.0, 2.0, 3.0]",
        ] {
            let err = Config::from_toml(&format!("[replay]\nsamples_per_insert_bounds = {bad}\n"))
                .unwrap_err();
            assert!(
                err.to_string().contains("replay.samples_per_insert_bounds"),
                "{bad}: {err}"
            );
        }
        // The window is checked against the upper bound, as for a fixed ratio of 512: 33
        // inserts hold one published batch of 64 and one learner batch; 32 do not.
        let window = |t: u32| {
            Config::from_toml(&format!(
                "[replay]\nsamples_per_insert = 1.0\nsamples_per_insert_bounds = [8.0, 512.0]\n\
                 rate_tolerance = {t}.0\n"
            ))
        };
        assert!(window(33).is_ok());
        assert!(
            window(32)
                .unwrap_err()
                .to_string()
                .contains("replay.rate_tolerance")
        );
    }

    #[test]
    fn round_trips_through_toml() {
        let mut c = Config::default();
        c.sim.actions = SimConfig::evenly_spaced_actions(7, 0.6);
        c.sim.weather = Weather::Fog;
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
    }

    #[test]
    fn the_password_is_never_printed_or_saved() {
        let mut c = Config::default();
        c.net.user = "actor".into();
        c.net.password = "s3cret-pw".into();
        let text = c.to_toml();
        assert!(!text.contains("s3cret-pw"), "{text}");
        assert_eq!(Config::from_toml(&text).unwrap().net.user, "actor");
    }

    #[test]
    fn names_parse() {
        assert_eq!("left-turn".parse::<TrackKind>(), Ok(TrackKind::LeftTurn));
        assert!(
            "loop"
                .parse::<TrackKind>()
                .unwrap_err()
                .contains("right-turn")
        );
        assert_eq!("fog".parse::<Weather>(), Ok(Weather::Fog));
        assert_eq!(
            SimConfig::evenly_spaced_actions(3, 0.4),
            vec![-0.4, 0.0, 0.4]
        );
    }
}
