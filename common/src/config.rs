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
    /// A straight, a bend one way, a short straight, a bend the other way (60–100° each,
    /// radius 18–35 m), a straight.
    SBend,
    /// A straight, a tight 150–180° bend either way (radius 14–18 m) with a guard rail along
    /// its outer edge, a straight: the road comes back beside itself.
    Hairpin,
    /// Bends both ways of random radius (12–60 m) and angle with straights between, and guard
    /// rails at the road's edge on random stretches of either side.
    Random,
    /// City blocks: 90° corners to the right and to the left in random order, 25–60 m of
    /// straight between, guard rails on random stretches. The held-out family
    /// ([`TrackKind::HELD_OUT`]): never in training's `sim.tracks`, only evaluated.
    Town,
}

impl TrackKind {
    // New families go at the end: a kind's number seeds its tracks, so inserting one would
    // change every later kind's tracks.
    pub const ALL: [TrackKind; 8] = [
        TrackKind::Straight,
        TrackKind::RightTurn,
        TrackKind::LeftTurn,
        TrackKind::Curvy,
        TrackKind::SBend,
        TrackKind::Hairpin,
        TrackKind::Random,
        TrackKind::Town,
    ];

    /// The families the paper's work and the first perception data sets knew.
    pub const ORIGINAL: [TrackKind; 4] = [
        TrackKind::Straight,
        TrackKind::RightTurn,
        TrackKind::LeftTurn,
        TrackKind::Curvy,
    ];

    /// The family kept out of training (refused in `sim.tracks`): how a policy drives roads
    /// it never saw. It has corners both ways.
    pub const HELD_OUT: TrackKind = TrackKind::Town;

    /// Every family training may draw from (all but [`TrackKind::HELD_OUT`]).
    pub fn training() -> impl Iterator<Item = TrackKind> {
        Self::ALL.into_iter().filter(|&k| k != Self::HELD_OUT)
    }

    pub fn name(self) -> &'static str {
        match self {
            TrackKind::Straight => "straight",
            TrackKind::RightTurn => "right-turn",
            TrackKind::LeftTurn => "left-turn",
            TrackKind::Curvy => "curvy",
            TrackKind::SBend => "s-bend",
            TrackKind::Hairpin => "hairpin",
            TrackKind::Random => "random",
            TrackKind::Town => "town",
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
    /// Dark, lit by the car's own headlights.
    Night,
    /// Dense spray, streaks of rain across the image, a soaked road.
    HeavyRain,
}

impl Weather {
    pub const ALL: [Weather; 7] = [
        Weather::Clear,
        Weather::Overcast,
        Weather::Wet,
        Weather::Sunset,
        Weather::Fog,
        Weather::Night,
        Weather::HeavyRain,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Weather::Clear => "clear",
            Weather::Overcast => "overcast",
            Weather::Wet => "wet",
            Weather::Sunset => "sunset",
            Weather::Fog => "fog",
            Weather::Night => "night",
            Weather::HeavyRain => "heavy-rain",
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

/// The reward function.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardKind {
    /// The paper's: 1 in lane, 1 − 6l² − 24r² otherwise, −5 on a crash.
    Paper,
    /// The paper's, minus a penalty that grows continuously as the car nears a barrier, so
    /// that the step before an impact is worth nearly as little as the impact.
    BarrierAware,
}

/// `[sim]`: the driving world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Track layout.
    pub track: TrackKind,
    /// Track families training episodes are drawn from, one per episode by its seed (empty:
    /// always `track`). The held-out family may not be one of them. Evaluations name their
    /// track themselves.
    pub tracks: Vec<TrackKind>,
    /// Weather preset.
    pub weather: Weather,
    /// Weathers training episodes are drawn from, one per episode by its seed (empty: always
    /// `weather`). Evaluations name their weather themselves.
    pub weathers: Vec<Weather>,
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
    /// Reward function.
    pub reward: RewardKind,
    /// Barrier-aware reward: distance from a barrier, metres, below which the penalty starts.
    pub barrier_margin: f32,
    /// Lane-keeping term: `lane_keeping · (offset / (lane width / 2))²` is taken off the reward,
    /// `offset` being the car centre's distance from its own lane's centre (0: off, the paper).
    pub lane_keeping: f32,
    /// Smooth-steering term: `steer_change_penalty · |steer − previous steer|` is taken off the
    /// reward (0: off, the paper).
    pub steer_change_penalty: f32,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            track: TrackKind::RightTurn,
            tracks: Vec::new(),
            weather: Weather::Clear,
            weathers: Vec::new(),
            dt: 0.1,
            max_episode_steps: 500,
            target_speed: 6.0,
            max_steer_deg: 35.0,
            actions: vec![-0.4, 0.0, 0.4],
            reward: RewardKind::Paper,
            barrier_margin: 2.0,
            lane_keeping: 0.0,
            steer_change_penalty: 0.0,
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
        if !(self.barrier_margin > 0.0 && self.barrier_margin <= 10.0) {
            return Err(invalid("sim.barrier_margin", "must be in (0, 10] m"));
        }
        if !(0.0..=6.0).contains(&self.lane_keeping) {
            return Err(invalid("sim.lane_keeping", "must be in [0, 6]"));
        }
        if !(0.0..=6.0).contains(&self.steer_change_penalty) {
            return Err(invalid("sim.steer_change_penalty", "must be in [0, 6]"));
        }
        if self.tracks.contains(&TrackKind::HELD_OUT) {
            return Err(invalid(
                "sim.tracks",
                format!(
                    "`{}` is the held-out family: it is only evaluated, never trained on",
                    TrackKind::HELD_OUT
                ),
            ));
        }
        if self.tracks.len() > 64 {
            return Err(invalid("sim.tracks", "at most 64 entries"));
        }
        Ok(())
    }
}

/// `[collect]`: recording the perception data set by random driving.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectConfig {
    /// Episodes to record (spread evenly over `tracks` and every weather preset).
    pub episodes: u32,
    /// Track families recorded (default: the original four, which every shipped encoder's
    /// data set was recorded on).
    pub tracks: Vec<TrackKind>,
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
            tracks: TrackKind::ORIGINAL.to_vec(),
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
        if self.tracks.is_empty() || self.tracks.len() > 64 {
            return Err(invalid("collect.tracks", "needs 1 to 64 track families"));
        }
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
    /// Random photometric changes of training images (colour cast, brightness, contrast,
    /// desaturation, haze) so that the latent ignores weather-like changes.
    pub augment: bool,
    /// Share of augmented training images also made dark but for a lamp-lit patch (low light).
    pub augment_dark: f64,
    /// Share of augmented training images also crossed by bright slanted streaks (rain-like).
    pub augment_streaks: f64,
    /// What the model reads: "rgb" (the camera) or "labels" (the label autoencoder).
    pub input: PerceptionInput,
    /// Train the decoder alone on the encoder of `perception train --init`, which is kept bit
    /// for bit (a decoder for a shipped encoder that lacks one).
    pub decoder_only: bool,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        PerceptionConfig {
            preset: "tiny".into(),
            held_out_weather: vec![Weather::Sunset, Weather::Night, Weather::HeavyRain],
            batch_size: 16,
            learning_rate: 1e-3,
            train_steps: 6000,
            checkpoint_every: 250,
            seed: 7,
            threads: 0,
            augment: true,
            augment_dark: 0.0,
            augment_streaks: 0.0,
            input: PerceptionInput::Rgb,
            decoder_only: false,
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
        for (key, share) in [
            ("perception.augment_dark", self.augment_dark),
            ("perception.augment_streaks", self.augment_streaks),
        ] {
            if !(0.0..=1.0).contains(&share) {
                return Err(invalid(key, "must be a share in [0, 1]"));
            }
            if share > 0.0 && !self.augment {
                return Err(invalid(key, "needs `augment = true`"));
            }
        }
        Ok(())
    }
}

/// What a perception model reads: the camera image, or (the label autoencoder, whose IoU is
/// the ceiling of any RGB encoder with the same bottleneck) the true label image, drawn in the
/// class colours of [`crate::classes::colorize`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PerceptionInput {
    #[default]
    Rgb,
    Labels,
}

/// `[run]`: where a run lives and what it is called on the network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Run name: the second element of every key expression (`latentdrive/<name>/…`).
    pub name: String,
    /// Run folder: config, metrics, plots, checkpoints, logs, replay snapshots.
    pub dir: String,
    /// Stop after this many environment steps, all actors together (0: no limit).
    pub max_steps: u64,
    /// Actor processes `latentdrive train` starts on this machine.
    pub actors: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            name: "default".into(),
            dir: "runs/default".into(),
            max_steps: 150_000,
            actors: 1,
        }
    }
}

/// Whether a run name is usable inside key expressions: 1–64 of `[A-Za-z0-9_-]`.
pub fn valid_run_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

impl RunConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !valid_run_name(&self.name) {
            return Err(invalid(
                "run.name",
                format!(
                    "`{}` must be 1–64 characters of A–Z, a–z, 0–9, _ and -",
                    self.name
                ),
            ));
        }
        if self.dir.is_empty() {
            return Err(invalid("run.dir", "must not be empty"));
        }
        if self.actors > 64 {
            return Err(invalid(
                "run.actors",
                "at most 64 actor processes on one machine",
            ));
        }
        Ok(())
    }
}

/// Zenoh session mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NetMode {
    Peer,
    Client,
    Router,
}

/// `[net]`: how a process joins the zenoh network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// "peer", "client" (through a router) or "router".
    pub mode: NetMode,
    /// Endpoints to connect to, e.g. ["tcp/10.0.0.5:7447"].
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. ["tcp/0.0.0.0:7447"].
    pub listen: Vec<String>,
    /// UDP multicast scouting (off: explicit endpoints only; multicast does not cross docker
    /// networks or most clouds).
    pub multicast_scouting: bool,
    /// Link lease, ms: a silent peer is declared dead (and its liveliness tokens dropped)
    /// after this long.
    pub lease_ms: u64,
    /// Keep-alive messages per lease.
    pub keep_alive: u32,
    /// Zenoh user name and password for authenticated deployments (empty: none).
    pub user: String,
    pub password: String,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            mode: NetMode::Peer,
            connect: Vec::new(),
            listen: Vec::new(),
            multicast_scouting: false,
            lease_ms: 3000,
            keep_alive: 4,
            user: String::new(),
            password: String::new(),
        }
    }
}

impl NetConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        for e in self.connect.iter().chain(&self.listen) {
            let Some((proto, addr)) = e.split_once('/') else {
                return Err(invalid(
                    "net.connect",
                    format!("`{e}` is not an endpoint like tcp/HOST:PORT"),
                ));
            };
            if proto.is_empty() || addr.is_empty() {
                return Err(invalid(
                    "net.connect",
                    format!("`{e}` is not an endpoint like tcp/HOST:PORT"),
                ));
            }
        }
        if self.lease_ms < 500 || self.lease_ms > 600_000 {
            return Err(invalid("net.lease_ms", "must be between 500 and 600000"));
        }
        if self.keep_alive == 0 {
            return Err(invalid("net.keep_alive", "must be at least 1"));
        }
        // A user without a password is allowed here (saved configurations leave the password
        // out; it comes from LATENTDRIVE_ZENOH_PASSWORD); opening a session then asks for it.
        if self.user.is_empty() && !self.password.is_empty() {
            return Err(invalid(
                "net.password",
                "a password needs a user (net.user)",
            ));
        }
        Ok(())
    }
}

/// `[replay]`: the replay table (Reverb semantics).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Transitions held; the oldest is removed first (the paper's 7500).
    pub capacity: usize,
    /// Transitions before the first sample (CleanRL's learning_starts).
    pub min_size: usize,
    /// Sampled transitions per inserted one: 512 keeps the paper's pace of one update of 512
    /// per environment step (all actors together). 0 switches the rate limiter off.
    pub samples_per_insert: f64,
    /// The flat-out mode, `[min, max]` (empty: off): instead of holding `samples_per_insert`,
    /// the learner samples as fast as it can and the actors insert as fast as they can while
    /// the samples per insert stay between `min` and `max` over a window of `rate_tolerance`
    /// inserts; `samples_per_insert` is then unused.
    pub samples_per_insert_bounds: Vec<f64>,
    /// How many inserts the learner may lead or lag that pace by (the bounds' window).
    pub rate_tolerance: f64,
    /// Prioritized replay (sum tree) instead of uniform sampling.
    pub prioritized: bool,
    /// Prioritization exponent α.
    pub alpha: f64,
    /// Importance-sampling exponent β at the start; it anneals linearly to 1.
    pub beta_start: f64,
    /// Sampled batches over which β reaches 1 (0: 1 at once).
    pub beta_steps: u64,
    /// Added to every updated priority, so that no transition becomes impossible to draw.
    pub priority_epsilon: f64,
    /// Snapshot the table to the run folder this often, seconds (a write-ahead log covers
    /// the time between).
    pub snapshot_every_s: f64,
    /// Seed of the sampling.
    pub seed: u64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            capacity: 7500,
            min_size: 1000,
            samples_per_insert: 512.0,
            samples_per_insert_bounds: Vec::new(),
            rate_tolerance: 2000.0,
            prioritized: false,
            alpha: 0.6,
            beta_start: 0.4,
            beta_steps: 100_000,
            priority_epsilon: 1e-6,
            snapshot_every_s: 10.0,
            seed: 11,
        }
    }
}

impl ReplayConfig {
    /// The most samples per insert the rate limiter allows: `samples_per_insert`, or the upper
    /// bound in the flat-out mode (0: off).
    pub fn max_samples_per_insert(&self) -> f64 {
        match self.samples_per_insert_bounds[..] {
            [_, max] => max,
            _ => self.samples_per_insert,
        }
    }

    /// The flat-out mode's `(min, max)`, when it is on.
    pub fn flat_out(&self) -> Option<(f64, f64)> {
        match self.samples_per_insert_bounds[..] {
            [min, max] => Some((min, max)),
            _ => None,
        }
    }
}

/// The largest replay capacity (about 9 GB of transitions).
pub const MAX_CAPACITY: usize = 1 << 24;

impl ReplayConfig {
    /// The checks that keep the table sound: a capacity in `1..=MAX_CAPACITY`, a minimum size
    /// within it, `alpha` and `beta_start` in `[0, 1]`, a positive `priority_epsilon`, a
    /// non-negative ratio and a tolerance of at least one insert (with less, inserts and
    /// samples block each other once the minimum size is reached).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=MAX_CAPACITY).contains(&self.capacity) {
            return Err(invalid(
                "replay.capacity",
                format!("must be between 1 and {MAX_CAPACITY}"),
            ));
        }
        if self.min_size == 0 || self.min_size > self.capacity {
            return Err(invalid(
                "replay.min_size",
                "must be between 1 and the capacity",
            ));
        }
        if !(self.samples_per_insert >= 0.0 && self.samples_per_insert.is_finite()) {
            return Err(invalid(
                "replay.samples_per_insert",
                "must be 0 (off) or positive",
            ));
        }
        match self.samples_per_insert_bounds[..] {
            [] => {}
            [min, max] if min >= 0.0 && min <= max && max > 0.0 && max.is_finite() => {}
            _ => {
                return Err(invalid(
                    "replay.samples_per_insert_bounds",
                    "must be empty (off) or [min, max] with 0 <= min <= max and max > 0, \
                     e.g. [32.0, 512.0]",
                ));
            }
        }
        if !(self.rate_tolerance >= 1.0 && self.rate_tolerance.is_finite()) {
            return Err(invalid("replay.rate_tolerance", "must be at least 1"));
        }
        if !(0.0..=1.0).contains(&self.alpha) {
            return Err(invalid("replay.alpha", "must be in [0, 1]"));
        }
        if !(0.0..=1.0).contains(&self.beta_start) {
            return Err(invalid("replay.beta_start", "must be in [0, 1]"));
        }
        if !(self.priority_epsilon > 0.0 && self.priority_epsilon.is_finite()) {
            return Err(invalid(
                "replay.priority_epsilon",
                "must be positive and finite",
            ));
        }
        if self.snapshot_every_s.is_nan() || self.snapshot_every_s <= 0.0 {
            return Err(invalid("replay.snapshot_every_s", "must be positive"));
        }
        Ok(())
    }
}

/// Most hidden layers the Q-network may have (`learner.hidden`).
pub const MAX_HIDDEN_LAYERS: usize = 8;
/// Widest hidden layer the Q-network may have (`learner.hidden`).
pub const MAX_HIDDEN_WIDTH: usize = 4096;

/// `[learner]`: the DQN.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Widths of the Q-network's hidden layers, input side first (the paper's 100, 50, 25, 15,
    /// 8).
    pub hidden: Vec<usize>,
    /// The network also sees the previous action, one-hot after the latent (all zeros at an
    /// episode's first step): what `sim.steer_change_penalty` charges depends on it. Off in the
    /// paper. Needs one-step transitions (`actor.n_step = 1`).
    pub previous_action: bool,
    /// Transitions per update (the paper's 512).
    pub batch_size: usize,
    /// Discount factor γ (the paper's 0.999).
    pub gamma: f64,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// Copy the online network into the target network every this many updates (256).
    pub target_update_period: u64,
    /// Broadcast the weights to the actors every this many updates (256).
    pub weights_period: u64,
    /// Double DQN targets (off in the paper).
    pub double_dqn: bool,
    /// Huber instead of ½·td² loss (off in the paper).
    pub huber: bool,
    /// Where the Huber loss turns from quadratic to linear.
    pub huber_delta: f64,
    /// Clip each parameter's gradient to this L2 norm before Adam (0: off).
    pub max_grad_norm: f64,
    /// Save a checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// Sample requests kept in flight to the replay service.
    pub requests_in_flight: usize,
    /// Keep the replay table inside the learner's process instead of querying the service.
    pub colocated_replay: bool,
    /// CPU threads of the network backend (1 measured fastest for this MLP).
    pub threads: usize,
    /// CPU priority of the learner process as a `nice` value, 0 (normal) to 19: a flat-out
    /// learner on a machine it shares with actors takes at 10 only what CPU they leave.
    pub nice: u8,
    /// Seed of the weight initialization.
    pub seed: u64,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            hidden: vec![100, 50, 25, 15, 8],
            previous_action: false,
            batch_size: 512,
            gamma: 0.999,
            learning_rate: 1e-4,
            target_update_period: 256,
            weights_period: 256,
            double_dqn: false,
            huber: false,
            huber_delta: 1.0,
            max_grad_norm: 10.0,
            checkpoint_every: 5000,
            requests_in_flight: 4,
            colocated_replay: false,
            threads: 1,
            nice: 0,
            seed: 5,
        }
    }
}

impl LearnerConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.hidden.len() > MAX_HIDDEN_LAYERS
            || self
                .hidden
                .iter()
                .any(|w| !(1..=MAX_HIDDEN_WIDTH).contains(w))
        {
            return Err(invalid(
                "learner.hidden",
                format!(
                    "must be at most {MAX_HIDDEN_LAYERS} widths, each between 1 and {MAX_HIDDEN_WIDTH}"
                ),
            ));
        }
        if self.batch_size == 0 || self.batch_size > 16384 {
            return Err(invalid("learner.batch_size", "must be between 1 and 16384"));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(invalid("learner.gamma", "must be in (0, 1]"));
        }
        if self.nice > 19 {
            return Err(invalid("learner.nice", "must be between 0 and 19"));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate < 1.0) {
            return Err(invalid("learner.learning_rate", "must be in (0, 1)"));
        }
        if !(self.huber_delta > 0.0 && self.huber_delta.is_finite()) {
            return Err(invalid(
                "learner.huber_delta",
                "must be positive and finite",
            ));
        }
        if !(self.max_grad_norm >= 0.0 && self.max_grad_norm.is_finite()) {
            return Err(invalid(
                "learner.max_grad_norm",
                "must be 0 (off) or positive",
            ));
        }
        if self.target_update_period == 0 || self.weights_period == 0 || self.checkpoint_every == 0
        {
            return Err(invalid(
                "learner.target_update_period",
                "target_update_period, weights_period and checkpoint_every must be at least 1",
            ));
        }
        if self.requests_in_flight == 0 || self.requests_in_flight > 64 {
            return Err(invalid(
                "learner.requests_in_flight",
                "must be between 1 and 64",
            ));
        }
        if self.threads == 0 || self.threads > 256 {
            return Err(invalid("learner.threads", "must be between 1 and 256"));
        }
        Ok(())
    }
}

/// `[actor]`: environments, encoder and exploration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Environments per actor process (stepped and rendered together).
    pub envs: usize,
    /// Groups the environments are split into: while the second group's cameras render, the
    /// first group's frames are encoded (1: one group, nothing overlapped).
    pub lanes: usize,
    /// Transitions per published message.
    pub publish_batch: usize,
    /// Messages held while no replay service is alive; beyond this the oldest are dropped
    /// (and counted in the actor's status).
    pub outbox_batches: usize,
    /// Model folder of the perception encoder.
    pub encoder: String,
    /// ε at the start (the paper's 0.9).
    pub epsilon_start: f64,
    /// ε at the end of the decay (the paper: below 0.05 after 10^5 steps).
    pub epsilon_end: f64,
    /// Environment steps, all actors together, over which ε falls linearly.
    pub epsilon_decay_steps: u64,
    /// Ape-X's constant per-actor ε_i = base^(1 + 7·i/(N−1)) instead of the decay.
    pub per_actor_epsilon: bool,
    /// Ape-X's base ε (0.4).
    pub per_actor_epsilon_base: f64,
    /// n of n-step returns (1: the paper's one-step targets).
    pub n_step: usize,
    /// Count-based novelty bonus β: a transition into a state whose latent hash was visited
    /// n times earns β/√n on top of its reward (0: off).
    pub novelty_bonus: f64,
    /// Bits of the SimHash of the latent that novelty counts visits of.
    pub novelty_bits: usize,
    /// Share of the training frames the actor makes dark, but for a lamp-lit patch, before it
    /// encodes them (perception's low-light augmentation; 0: off). Evaluation never changes
    /// frames.
    pub augment_dark: f64,
    /// Share of the training frames the actor crosses with bright slanted streaks (rain-like)
    /// before it encodes them (0: off).
    pub augment_streaks: f64,
    /// Seed of episodes and exploration; each actor mixes in its id.
    pub seed: u64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            envs: 8,
            lanes: 2,
            publish_batch: 64,
            outbox_batches: 4096,
            encoder: "models/encoder-default".into(),
            epsilon_start: 0.9,
            epsilon_end: 0.05,
            epsilon_decay_steps: 100_000,
            per_actor_epsilon: false,
            per_actor_epsilon_base: 0.4,
            n_step: 1,
            novelty_bonus: 0.0,
            novelty_bits: 16,
            augment_dark: 0.0,
            augment_streaks: 0.0,
            seed: 3,
        }
    }
}

impl ActorConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.envs == 0 || self.envs > 256 {
            return Err(invalid("actor.envs", "must be between 1 and 256"));
        }
        if !(1..=2).contains(&self.lanes) {
            return Err(invalid("actor.lanes", "must be 1 or 2"));
        }
        if self.publish_batch == 0 || self.publish_batch > 4096 {
            return Err(invalid("actor.publish_batch", "must be between 1 and 4096"));
        }
        if self.outbox_batches == 0 || self.outbox_batches > 1 << 20 {
            return Err(invalid(
                "actor.outbox_batches",
                "must be between 1 and 1048576",
            ));
        }
        for (key, v) in [
            ("actor.epsilon_start", self.epsilon_start),
            ("actor.epsilon_end", self.epsilon_end),
            ("actor.per_actor_epsilon_base", self.per_actor_epsilon_base),
            ("actor.augment_dark", self.augment_dark),
            ("actor.augment_streaks", self.augment_streaks),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(key, "must be in [0, 1]"));
            }
        }
        if self.n_step == 0 || self.n_step > 32 {
            return Err(invalid("actor.n_step", "must be between 1 and 32"));
        }
        if !(self.novelty_bonus >= 0.0 && self.novelty_bonus.is_finite()) {
            return Err(invalid(
                "actor.novelty_bonus",
                "must be 0 (off) or positive",
            ));
        }
        if self.novelty_bits == 0 || self.novelty_bits > 64 {
            return Err(invalid("actor.novelty_bits", "must be between 1 and 64"));
        }
        Ok(())
    }
}

/// `[eval]`: greedy evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes per evaluation.
    pub episodes: u32,
    /// First track seed of the evaluation episodes (kept apart from training seeds).
    pub seed: u64,
    /// Environments evaluated together.
    pub envs: usize,
    /// Groups the environments are split into: while one group's cameras render, the next
    /// group's frames are encoded and its actions chosen (1: one group, nothing overlapped).
    /// The results do not depend on it.
    pub lanes: usize,
}

impl EvalConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.episodes == 0 {
            return Err(invalid("eval.episodes", "must be at least 1"));
        }
        if self.envs == 0 || self.envs > 256 {
            return Err(invalid("eval.envs", "must be between 1 and 256"));
        }
        if !(1..=2).contains(&self.lanes) {
            return Err(invalid("eval.lanes", "must be 1 or 2"));
        }
        Ok(())
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            episodes: 100,
            seed: 1_000_000,
            envs: 16,
            lanes: 2,
        }
    }
}

/// The whole configuration file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn documented_default_file_is_the_default() {
        let text = include_str!("../../config/default.toml");
        assert_eq!(Config::from_toml(text).unwrap(), Config::default());
    }

    #[test]
    fn every_shipped_configuration_parses_and_validates() {
        for (name, text) in [
            ("compose.toml", include_str!("../../config/compose.toml")),
            (
                "encoder-default.toml",
                include_str!("../../config/encoder-default.toml"),
            ),
            (
                "models/encoder-default/config.toml",
                include_str!("../../models/encoder-default/config.toml"),
            ),
            (
                "encoder-augmented.toml",
                include_str!("../../config/encoder-augmented.toml"),
            ),
            (
                "models/encoder-augmented/config.toml",
                include_str!("../../models/encoder-augmented/config.toml"),
            ),
            (
                "models/policy-paper-right-turn/config.toml",
                include_str!("../../models/policy-paper-right-turn/config.toml"),
            ),
        ] {
            let c = Config::from_toml(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        let compose = Config::from_toml(include_str!("../../config/compose.toml")).unwrap();
        assert_eq!(compose.net.mode, NetMode::Client);
        assert_eq!(compose.net.connect, vec!["tcp/router:7447".to_string()]);
        // The compose stack's learner runs flat out (more actors lower the ratio, to 128).
        assert_eq!(compose.replay.flat_out(), Some((128.0, 512.0)));
        let enc = Config::from_toml(include_str!("../../config/encoder-default.toml")).unwrap();
        assert!(!enc.perception.augment);
        assert_eq!(enc.perception.train_steps, 3000);
        let aug = Config::from_toml(include_str!("../../config/encoder-augmented.toml")).unwrap();
        assert!(aug.perception.augment);
        assert_eq!(aug.perception.train_steps, 2000);
        assert_eq!(aug.perception.learning_rate, 0.0005);
        let low = Config::from_toml(include_str!("../../config/encoder-lowlight.toml")).unwrap();
        assert_eq!(
            (low.perception.augment_dark, low.perception.augment_streaks),
            (0.3, 0.3)
        );
        assert_eq!(low.perception.train_steps, 3000);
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
            ("[actor]\naugment_dark = -0.1\n", "actor.augment_dark"),
            ("[actor]\naugment_streaks = 2.0\n", "actor.augment_streaks"),
            ("[eval]\nepisodes = 0\n", "eval.episodes"),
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
