//! The one LatentDrive configuration: a TOML file whose every key is documented in
//! `config/default.toml`, parsed with unknown keys rejected and validated into typed structs.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::Path;
use std::str::FromStr;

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
    #[error("invalid value for `{key}`: {reason}")]
    Invalid { key: &'static str, reason: String },
}

fn invalid(key: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        reason: reason.into(),
    }
}

/// The track layouts the simulator can generate from a seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrackKind {
    /// A long straight road.
    Straight,
    /// A straight, a 90° right turn, a straight.
    RightTurn,
    /// A straight, a 90° left turn, a straight; barriers on both road edges.
    LeftTurn,
    /// Alternating bends of random radius and angle.
    Curvy,
}

impl TrackKind {
    pub const ALL: [TrackKind; 4] = [
        TrackKind::Straight,
        TrackKind::RightTurn,
        TrackKind::LeftTurn,
        TrackKind::Curvy,
    ];

    pub fn name(self) -> &'static str {
        match self {
            TrackKind::Straight => "straight",
            TrackKind::RightTurn => "right-turn",
            TrackKind::LeftTurn => "left-turn",
            TrackKind::Curvy => "curvy",
        }
    }
}

/// Weather presets: they change lighting, colours and fog in the RGB image, never a label.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Weather {
    Clear,
    Overcast,
    Wet,
    Sunset,
    Fog,
}

impl Weather {
    pub const ALL: [Weather; 5] = [
        Weather::Clear,
        Weather::Overcast,
        Weather::Wet,
        Weather::Sunset,
        Weather::Fog,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Weather::Clear => "clear",
            Weather::Overcast => "overcast",
            Weather::Wet => "wet",
            Weather::Sunset => "sunset",
            Weather::Fog => "fog",
        }
    }
}

macro_rules! name_parsing {
    ($ty:ty, $what:literal) => {
        impl FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                <$ty>::ALL
                    .iter()
                    .copied()
                    .find(|v| v.name() == s)
                    .ok_or_else(|| {
                        let names: Vec<_> = <$ty>::ALL.iter().map(|v| v.name()).collect();
                        format!(
                            "unknown {} `{}` (expected one of: {})",
                            $what,
                            s,
                            names.join(", ")
                        )
                    })
            }
        }
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}
name_parsing!(TrackKind, "track");
name_parsing!(Weather, "weather");

/// `[sim]`: the driving world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Track layout.
    pub track: TrackKind,
    /// Weather preset.
    pub weather: Weather,
    /// Fixed simulation step, seconds.
    pub dt: f32,
    /// An episode is truncated after this many steps (the paper's N).
    pub max_episode_steps: u32,
    /// Speed the longitudinal controller holds, m/s.
    pub target_speed: f32,
    /// Steering wheel angle at |steer| = 1, degrees.
    pub max_steer_deg: f32,
    /// The discrete action set: normalized steering values in [-1, 1], positive steers right.
    pub actions: Vec<f32>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            track: TrackKind::RightTurn,
            weather: Weather::Clear,
            dt: 0.1,
            max_episode_steps: 500,
            target_speed: 6.0,
            max_steer_deg: 35.0,
            actions: vec![-0.4, 0.0, 0.4],
        }
    }
}

impl SimConfig {
    /// `n` evenly spaced steering values from `-max` to `max` (n odd, so 0 is one of them).
    pub fn evenly_spaced_actions(n: usize, max: f32) -> Vec<f32> {
        assert!(n >= 2);
        (0..n)
            .map(|i| -max + 2.0 * max * i as f32 / (n - 1) as f32)
            .collect()
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.dt > 0.0 && self.dt <= 0.5) {
            return Err(invalid(
                "sim.dt",
                format!("{} is not in (0, 0.5] s", self.dt),
            ));
        }
        if self.max_episode_steps == 0 {
            return Err(invalid("sim.max_episode_steps", "must be at least 1"));
        }
        if !(self.target_speed > 0.0 && self.target_speed <= 30.0) {
            return Err(invalid(
                "sim.target_speed",
                format!("{} is not in (0, 30] m/s", self.target_speed),
            ));
        }
        if !(self.max_steer_deg > 0.0 && self.max_steer_deg < 80.0) {
            return Err(invalid(
                "sim.max_steer_deg",
                format!("{} is not in (0, 80) degrees", self.max_steer_deg),
            ));
        }
        if self.actions.len() < 2 || self.actions.len() > 255 {
            return Err(invalid("sim.actions", "needs between 2 and 255 values"));
        }
        if let Some(a) = self.actions.iter().find(|a| !(-1.0..=1.0).contains(*a)) {
            return Err(invalid("sim.actions", format!("{a} is outside [-1, 1]")));
        }
        if self.actions.windows(2).any(|w| w[0] >= w[1]) {
            return Err(invalid("sim.actions", "values must be strictly increasing"));
        }
        Ok(())
    }
}

/// `[collect]`: recording the perception data set by random driving.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectConfig {
    /// Episodes to record (spread evenly over every track kind and weather preset).
    pub episodes: u32,
    /// Record one frame in this many steps (consecutive frames are nearly identical).
    pub frame_every: u32,
    /// An episode of random driving stops after this many steps.
    pub max_episode_steps: u32,
    /// A random steering value is held for 1 to this many steps.
    pub max_hold_steps: u32,
    /// Environments driven and rendered together.
    pub envs: usize,
    /// Seed of the episode seeds and the random decisions.
    pub seed: u64,
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig {
            episodes: 2000,
            frame_every: 2,
            max_episode_steps: 150,
            max_hold_steps: 12,
            envs: 16,
            seed: 1,
        }
    }
}

impl CollectConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.episodes == 0 {
            return Err(invalid("collect.episodes", "must be at least 1"));
        }
        if self.frame_every == 0 || self.max_episode_steps == 0 || self.max_hold_steps == 0 {
            return Err(invalid(
                "collect.frame_every",
                "frame_every, max_episode_steps and max_hold_steps must be at least 1",
            ));
        }
        if self.envs == 0 || self.envs > 256 {
            return Err(invalid("collect.envs", "must be between 1 and 256"));
        }
        Ok(())
    }
}

/// `[perception]`: the encoder–decoder and its training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    /// Channel widths: "full" (64,128,256,512,512), "slim" (32,…,256) or "tiny" (16,…,128).
    pub preset: String,
    /// Weather presets kept out of training, to measure generalization.
    pub held_out_weather: Vec<Weather>,
    /// Images per training step.
    pub batch_size: usize,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// Training steps.
    pub train_steps: u64,
    /// Save a checkpoint every this many steps.
    pub checkpoint_every: u64,
    /// Seed of the weight initialization and the batch order.
    pub seed: u64,
    /// CPU threads for the neural-network backend (0: all cores).
    pub threads: usize,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        PerceptionConfig {
            preset: "tiny".into(),
            held_out_weather: vec![Weather::Sunset],
            batch_size: 16,
            learning_rate: 1e-3,
            train_steps: 3000,
            checkpoint_every: 250,
            seed: 7,
            threads: 0,
        }
    }
}

impl PerceptionConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !["full", "slim", "tiny"].contains(&self.preset.as_str()) {
            return Err(invalid(
                "perception.preset",
                format!("`{}` is not full, slim or tiny", self.preset),
            ));
        }
        if self.held_out_weather.len() >= Weather::ALL.len() {
            return Err(invalid(
                "perception.held_out_weather",
                "must leave a weather to train on",
            ));
        }
        if self.batch_size == 0 {
            return Err(invalid("perception.batch_size", "must be at least 1"));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate < 1.0) {
            return Err(invalid("perception.learning_rate", "must be in (0, 1)"));
        }
        if self.checkpoint_every == 0 {
            return Err(invalid("perception.checkpoint_every", "must be at least 1"));
        }
        Ok(())
    }
}

/// The whole configuration file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub sim: SimConfig,
    pub collect: CollectConfig,
    pub perception: PerceptionConfig,
}

impl Config {
    /// Parses and validates TOML text.
    pub fn from_toml(text: &str) -> Result<Config, ConfigError> {
        let config: Config = toml::from_str(text)?;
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
        self.sim.validate()?;
        self.collect.validate()?;
        self.perception.validate()
    }

    /// The configuration as TOML, for start-up logs and checkpoints.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot serialize: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn documented_default_file_is_the_default() {
        let text = include_str!("../../config/default.toml");
        assert_eq!(Config::from_toml(text).unwrap(), Config::default());
    }

    #[test]
    fn unknown_keys_are_rejected() {
        let err = Config::from_toml("[sim]\nspeed = 3\n").unwrap_err();
        assert!(err.to_string().contains("unknown field"), "{err}");
        let err = Config::from_toml("[simulator]\n").unwrap_err();
        assert!(err.to_string().contains("unknown field"), "{err}");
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
    fn round_trips_through_toml() {
        let mut c = Config::default();
        c.sim.actions = SimConfig::evenly_spaced_actions(7, 0.6);
        c.sim.weather = Weather::Fog;
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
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
