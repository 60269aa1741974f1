//! One episode's pure core: a track, the car's physical state, the step counter. The step is a
//! function of this explicit state, the configuration and the action, with a fixed `dt`: the
//! same scenario and actions give the same trajectory, bit for bit.

use crate::geometry::{LaneFractions, barrier_gap, lane_fractions};
use crate::physics::{CarParams, PhysicsWorld, Pose};
use crate::reward::{barrier_aware_reward, paper_reward, shaped_reward, terminates};
use crate::track::{LANE_WIDTH, START_S, Track};
use latentdrive_common::config::{RewardKind, SimConfig, TrackKind, Weather};
use std::sync::Arc;

/// What an episode is set in: the track layout, the weather and the seed that builds the track.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Scenario {
    pub track: TrackKind,
    pub weather: Weather,
    pub seed: u64,
}

impl Scenario {
    /// The configured track with this seed, in the configured weather; when `tracks` or
    /// `weathers` list several, the one this seed draws from them (fixed functions of the
    /// seed, independent of each other).
    pub fn from_config(cfg: &SimConfig, seed: u64) -> Self {
        let weather = if cfg.weathers.is_empty() {
            cfg.weather
        } else {
            let mixed = (seed ^ 0x5DEE_CE66_D1CE_4E5B).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 33;
            cfg.weathers[(mixed % cfg.weathers.len() as u64) as usize]
        };
        let track = if cfg.tracks.is_empty() {
            cfg.track
        } else {
            cfg.tracks
                [(splitmix64(seed ^ 0x7A3C_51E9_0D2B_F468) % cfg.tracks.len() as u64) as usize]
        };
        Scenario {
            track,
            weather,
            seed,
        }
    }
}

/// SplitMix64's finalizer: a seed's bits, well mixed.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Everything a step reports besides the images.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    /// Steps taken in this episode so far (0 right after a reset).
    pub step: u32,
    /// Normalized steering of the action taken (0 after a reset).
    pub steer: f32,
    pub reward: f32,
    /// The episode ended by a crash or by leaving the road.
    pub terminated: bool,
    /// The episode ended by the step limit.
    pub truncated: bool,
    pub crashed: bool,
    /// Fraction of the car in the opposing lane.
    pub l: f32,
    /// Fraction of the car off the road.
    pub r: f32,
    /// Distance driven along the route since the start, metres.
    pub distance: f32,
    /// Signed offset of the car's centre from its own lane's centre, metres, positive left.
    pub lateral_offset: f32,
    /// Speed along the heading, m/s.
    pub speed: f32,
    /// Distance from the footprint to the nearest barrier face, metres (infinite if none).
    pub barrier_gap: f32,
    pub pose: Pose,
}

impl StepInfo {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Centre of the car's own (right) lane.
pub const OWN_LANE_D: f32 = -LANE_WIDTH / 2.0;

/// Where the camera sits relative to the car and how it looks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraPose {
    /// Eye position, metres (x, y on the ground, z up).
    pub eye: [f32; 3],
    /// Heading, radians.
    pub yaw: f32,
    /// Downward tilt, radians (positive looks down).
    pub pitch: f32,
    /// Horizontal (= vertical) field of view, radians.
    pub fov: f32,
}

/// Camera mount: metres ahead of the car's centre, height, tilt and field of view.
pub const CAMERA_FORWARD: f32 = 1.2;
pub const CAMERA_HEIGHT: f32 = 1.45;
pub const CAMERA_PITCH_DEG: f32 = 8.0;
pub const CAMERA_FOV_DEG: f32 = 90.0;

/// One episode's state.
pub struct Episode {
    pub scenario: Scenario,
    pub track: Arc<Track>,
    car: CarParams,
    world: PhysicsWorld,
    steps: u32,
    hint: usize,
    last: StepInfo,
}

/// Metres an episode can drive, with a margin: how long tracks must be.
pub fn max_drive(cfg: &SimConfig) -> f32 {
    cfg.target_speed * cfg.dt * cfg.max_episode_steps as f32 * 1.1
}

impl Episode {
    /// Builds the scenario's track and puts the car at the start of its own lane, at speed.
    pub fn new(cfg: &SimConfig, scenario: Scenario) -> Episode {
        let track = Arc::new(Track::generate(
            scenario.track,
            scenario.seed,
            max_drive(cfg),
        ));
        Episode::on_track(cfg, scenario, track, START_S, OWN_LANE_D, 0.0)
    }

    /// The car at road coordinates `(s, d)`, turned `yaw_offset` from the road's heading.
    pub fn on_track(
        cfg: &SimConfig,
        scenario: Scenario,
        track: Arc<Track>,
        s: f32,
        d: f32,
        yaw_offset: f32,
    ) -> Episode {
        let car = CarParams::new(cfg.target_speed, cfg.max_steer_deg);
        let (_, heading, _) = track.frame_at(s);
        let p = track.world(s, d);
        let pose = Pose {
            x: p.x,
            y: p.y,
            yaw: heading + yaw_offset,
        };
        let world = PhysicsWorld::new(&track, &car, pose, cfg.target_speed, cfg.dt);
        let hint = track.project(p, None).index;
        let mut episode = Episode {
            scenario,
            track,
            car,
            world,
            steps: 0,
            hint,
            last: StepInfo {
                step: 0,
                steer: 0.0,
                reward: 0.0,
                terminated: false,
                truncated: false,
                crashed: false,
                l: 0.0,
                r: 0.0,
                distance: 0.0,
                lateral_offset: 0.0,
                speed: 0.0,
                barrier_gap: f32::INFINITY,
                pose,
            },
        };
        episode.last = episode.measure(0.0, false, cfg);
        episode.last.reward = 0.0;
        episode
    }

    /// The last step's report (or the reset's).
    pub fn info(&self) -> &StepInfo {
        &self.last
    }

    /// Signed curvature of the road where the car was at its last step, 1/m, positive where
    /// it bends left ([`Track::curvature_at`]); computed on demand (the outcome of a failed
    /// episode asks once), not on every step.
    pub fn curvature(&self) -> f32 {
        self.track.curvature_at(self.last.distance + START_S)
    }

    pub fn done(&self) -> bool {
        self.last.done()
    }

    /// Takes action `action` (an index into `cfg.actions`) for one step of `cfg.dt`.
    ///
    /// # Panics
    /// If `action` is out of range; the environment wrappers check it first.
    pub fn step(&mut self, cfg: &SimConfig, action: usize) -> StepInfo {
        let steer = cfg.actions[action];
        // Positive steering turns right, i.e. clockwise: a negative yaw rate.
        let crashed = self.world.step(&self.car, -steer * self.car.max_steer);
        self.steps += 1;
        self.last = self.measure(steer, crashed, cfg);
        self.last
    }

    fn measure(&mut self, steer: f32, crashed: bool, cfg: &SimConfig) -> StepInfo {
        let pose = self.world.pose();
        let pos = nalgebra::Point2::new(pose.x, pose.y);
        let centre = self.track.project(pos, Some(self.hint));
        self.hint = centre.index;
        let LaneFractions { l, r } =
            lane_fractions(&self.track, pos, pose.yaw, self.car.footprint, self.hint);
        let terminated = terminates(r, crashed);
        let end_of_road = centre.s >= self.track.length() - 1.0;
        let gap = barrier_gap(&self.track, pos, pose.yaw, self.car.footprint, self.hint);
        let lateral_offset = centre.d - OWN_LANE_D;
        let reward = match cfg.reward {
            RewardKind::Paper => paper_reward(l, r, crashed),
            RewardKind::BarrierAware => {
                barrier_aware_reward(l, r, crashed, gap, cfg.barrier_margin)
            }
        };
        // `self.last` still holds the previous step (steer 0 right after a reset). A crash stays
        // at the crash value: the shaping clips there.
        let reward = shaped_reward(
            reward,
            lateral_offset,
            LANE_WIDTH / 2.0,
            steer - self.last.steer,
            cfg.lane_keeping,
            cfg.steer_change_penalty,
        );
        StepInfo {
            step: self.steps,
            steer,
            reward,
            terminated,
            truncated: !terminated && (self.steps >= cfg.max_episode_steps || end_of_road),
            crashed,
            l,
            r,
            distance: centre.s - START_S,
            lateral_offset,
            speed: self.world.speed(),
            barrier_gap: gap.unwrap_or(f32::INFINITY),
            pose,
        }
    }

    /// The front camera's pose now.
    pub fn camera(&self) -> CameraPose {
        let p = self.last.pose;
        CameraPose {
            eye: [
                p.x + CAMERA_FORWARD * p.yaw.cos(),
                p.y + CAMERA_FORWARD * p.yaw.sin(),
                CAMERA_HEIGHT,
            ],
            yaw: p.yaw,
            pitch: CAMERA_PITCH_DEG.to_radians(),
            fov: CAMERA_FOV_DEG.to_radians(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::CRASH_REWARD;

    fn cfg() -> SimConfig {
        SimConfig::default()
    }

    fn scenario(track: TrackKind, seed: u64) -> Scenario {
        Scenario {
            track,
            weather: Weather::Clear,
            seed,
        }
    }

    #[test]
    fn starts_centred_in_own_lane_with_full_reward_ahead() {
        let mut e = Episode::new(&cfg(), scenario(TrackKind::Straight, 1));
        let i = e.info();
        assert_eq!((i.l, i.r, i.step), (0.0, 0.0, 0));
        assert!(i.lateral_offset.abs() < 1e-3);
        let s = e.step(&cfg(), 1);
        assert_eq!(s.reward, 1.0);
        assert!((s.speed - 6.0).abs() < 0.05, "{}", s.speed);
        assert!((s.distance - 0.6).abs() < 0.02, "{}", s.distance);
    }

    #[test]
    fn straight_ahead_on_a_straight_lasts_500_steps() {
        let c = cfg();
        let mut e = Episode::new(&c, scenario(TrackKind::Straight, 2));
        let mut n = 0;
        loop {
            let s = e.step(&c, 1);
            n += 1;
            assert!(!s.terminated, "step {n}: {s:?}");
            assert_eq!(s.reward, 1.0);
            if s.truncated {
                break;
            }
        }
        assert_eq!(n, 500);
        assert!((e.info().distance - 300.0).abs() < 1.0);
    }

    #[test]
    fn episodes_draw_their_weather_from_the_list_by_seed() {
        let one = cfg();
        assert!((0..50).all(|s| Scenario::from_config(&one, s).weather == Weather::Clear));
        let list = [
            Weather::Clear,
            Weather::Overcast,
            Weather::Wet,
            Weather::Fog,
        ];
        let many = SimConfig {
            weathers: list.to_vec(),
            ..cfg()
        };
        let drawn: Vec<Weather> = (0..400)
            .map(|s| Scenario::from_config(&many, s).weather)
            .collect();
        for w in list {
            let n = drawn.iter().filter(|d| **d == w).count();
            assert!((60..=140).contains(&n), "{w:?} drawn {n} times in 400");
        }
        assert!(!drawn.contains(&Weather::Sunset));
        let again: Vec<Weather> = (0..400)
            .map(|s| Scenario::from_config(&many, s).weather)
            .collect();
        assert_eq!(drawn, again, "a function of the seed");
    }

    #[test]
    fn episodes_draw_their_track_by_seed_independently_of_their_weather() {
        let one = cfg();
        assert!((0..50).all(|s| Scenario::from_config(&one, s).track == TrackKind::RightTurn));
        let tracks: Vec<TrackKind> = TrackKind::training().collect();
        let weathers = [
            Weather::Clear,
            Weather::Overcast,
            Weather::Wet,
            Weather::Fog,
        ];
        let mixed = SimConfig {
            tracks: tracks.clone(),
            weathers: weathers.to_vec(),
            ..cfg()
        };
        let n = 28_000u64;
        let mut pairs = std::collections::HashMap::new();
        for s in 0..n {
            let sc = Scenario::from_config(&mixed, s);
            assert_eq!(
                sc,
                Scenario::from_config(&mixed, s),
                "a function of the seed"
            );
            *pairs.entry((sc.track, sc.weather)).or_insert(0u64) += 1;
        }
        // Every (track, weather) pair about equally often: the two draws are independent.
        let expected = n as f64 / (tracks.len() * weathers.len()) as f64;
        assert_eq!(pairs.len(), tracks.len() * weathers.len());
        for (pair, count) in pairs {
            assert!(
                (count as f64 - expected).abs() < 0.15 * expected,
                "{pair:?} drawn {count} times, expected {expected}"
            );
        }
    }

    #[test]
    fn shaping_terms_take_exactly_their_weights_off_the_papers_reward() {
        let plain = cfg();
        let shaped = SimConfig {
            lane_keeping: 0.5,
            steer_change_penalty: 0.25,
            ..cfg()
        };
        let mut a = Episode::new(&plain, scenario(TrackKind::Curvy, 7));
        let mut b = Episode::new(&shaped, scenario(TrackKind::Curvy, 7));
        let mut prev_steer = 0.0;
        for k in 0..60 {
            let action = [0, 2, 2, 1, 0][k % 5];
            let (sa, sb) = (a.step(&plain, action), b.step(&shaped, action));
            assert_eq!(sa.pose, sb.pose, "shaping never changes the dynamics");
            if sa.done() {
                break;
            }
            let x = sa.lateral_offset / (LANE_WIDTH / 2.0);
            let want =
                (sa.reward - 0.5 * x * x - 0.25 * (sa.steer - prev_steer).abs()).max(CRASH_REWARD);
            assert!(
                (sb.reward - want).abs() < 1e-5,
                "step {k}: {} vs {want}",
                sb.reward
            );
            prev_steer = sa.steer;
        }
    }

    #[test]
    fn straight_into_the_left_turn_barrier_crashes() {
        let c = cfg();
        for seed in 0..5 {
            let mut e = Episode::new(&c, scenario(TrackKind::LeftTurn, seed));
            let mut last = *e.info();
            for _ in 0..c.max_episode_steps {
                let s = e.step(&c, 1);
                if s.done() {
                    last = s;
                    break;
                }
                // Up to the impact the car is still on the road: the paper's missing warning.
                assert!(s.r < 0.2, "{s:?}");
                last = s;
            }
            assert!(last.crashed && last.terminated, "seed {seed}: {last:?}");
            assert_eq!(last.reward, CRASH_REWARD);
            assert!(last.step < 200);
        }
    }

    #[test]
    fn barrier_aware_reward_has_no_jump_driving_straight_into_a_barrier() {
        // The bound: the penalty 6·(1 − gap/margin)² has its steepest slope, 12/margin per
        // metre of gap, at contact, and driving straight out of the bend closes the gap by
        // ~0.1–0.3 m per step (6 m/s · 0.1 s · sin of the heading error). Measured on these five
        // tracks (2026-12-15), the largest step-to-step change is 0.95 with the default 2 m
        // margin and 2.23 with config/best.toml's 0.8 m (which leaves a car centred in its lane,
        // 0.9 m from the guard rail, at the paper's reward); the bounds are 1.5 and 3 — against
        // the paper's jump of 6 from 1 to −5 at impact.
        for (margin, bound) in [(2.0, 1.5), (0.8, 3.0)] {
            let mut c = SimConfig {
                barrier_margin: margin,
                ..cfg()
            };
            for seed in 0..5 {
                let mut rewards = Vec::new();
                let mut paper = Vec::new();
                for kind in [RewardKind::BarrierAware, RewardKind::Paper] {
                    c.reward = kind;
                    let mut e = Episode::new(&c, scenario(TrackKind::LeftTurn, seed));
                    let mut rs = vec![];
                    while !e.done() {
                        let s = e.step(&c, 1);
                        rs.push((s.reward, s.barrier_gap));
                    }
                    assert!(
                        e.info().crashed,
                        "seed {seed}: drove straight into the barrier"
                    );
                    if kind == RewardKind::Paper {
                        paper = rs;
                    } else {
                        rewards = rs;
                    }
                }
                let worst = rewards
                    .windows(2)
                    .map(|w| (w[1].0 - w[0].0).abs())
                    .fold(0.0, f32::max);
                assert!(
                    worst < bound,
                    "margin {margin}, seed {seed}: jump {worst} in {rewards:?}"
                );
                let paper_jump = (paper[paper.len() - 1].0 - paper[paper.len() - 2].0).abs();
                assert!(
                    paper_jump >= 5.9,
                    "the paper's reward jumps at impact: {paper_jump}"
                );
                // Where no barrier is near, both rewards agree; the penalty starts inside the
                // margin (so the two differ somewhere before the crash).
                let mut differ = false;
                for (a, p) in rewards.iter().zip(&paper) {
                    if a.1 >= margin {
                        assert_eq!(a.0, p.0);
                    } else if a.0 != p.0 {
                        differ = true;
                    }
                }
                assert!(
                    differ,
                    "margin {margin}, seed {seed}: no penalty before impact"
                );
            }
        }
    }

    #[test]
    fn leaving_the_road_ends_the_episode() {
        let c = cfg();
        // Steer hard right on the straight: the car runs onto the sidewalk and beyond.
        let mut e = Episode::new(&c, scenario(TrackKind::Straight, 3));
        let mut end = None;
        for _ in 0..200 {
            let s = e.step(&c, 2);
            if s.done() {
                end = Some(s);
                break;
            }
        }
        let end = end.expect("episode must end");
        assert!(end.terminated && (end.r >= 0.5 || end.crashed), "{end:?}");
        assert!(end.reward <= -4.0 || end.crashed, "{end:?}");
    }

    #[test]
    fn half_off_the_edge_terminates() {
        let c = cfg();
        let track = Arc::new(Track::generate(TrackKind::Straight, 1, max_drive(&c)));
        let e = Episode::on_track(
            &c,
            scenario(TrackKind::Straight, 1),
            track,
            50.0,
            -crate::track::ROAD_HALF_WIDTH,
            0.0,
        );
        assert!((e.info().r - 0.5).abs() < 1e-3);
        assert!(e.info().terminated);
    }

    #[test]
    fn same_seed_same_trajectory() {
        let c = cfg();
        let run = || {
            let mut e = Episode::new(&c, scenario(TrackKind::Curvy, 9));
            (0..300)
                .map(|i| e.step(&c, (i / 7) % 3).pose)
                .collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }
}
