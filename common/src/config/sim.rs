//! `[sim]`: the driving world, with the track families, weathers and rewards it names.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The track layouts the simulator can generate from a seed.
/// Fewest actions a driver chooses between (one would be no choice).
pub const MIN_ACTIONS: usize = 2;
/// Most actions: an action travels as a `u8` index, and the weights message counts them in a
/// `u8`.
pub const MAX_ACTIONS: usize = 255;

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
#[serde(deny_unknown_fields)]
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
    /// `[sim]` of `config/default.toml`, where every default is written.
    fn default() -> Self {
        super::defaults().sim.clone()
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
        if !(MIN_ACTIONS..=MAX_ACTIONS).contains(&self.actions.len()) {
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
