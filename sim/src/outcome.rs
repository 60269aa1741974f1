//! How a failed episode ended: the failure kinds that tell perception's failures from
//! control's (issue 42): a crash or leaving the road, each on the inside or the outside of a
//! bend or on a straight, or swinging. A pure function of the episode's last step and its recent steering.

use crate::episode::{OWN_LANE_D, StepInfo};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Steps back over which steering reversals count as swinging.
pub const OSCILLATION_WINDOW: u32 = 50;
/// Reversals within [`OSCILLATION_WINDOW`] steps that make leaving the road an
/// [`Failure::Oscillation`]: three swings each way.
pub const OSCILLATION_REVERSALS: u32 = 6;
/// Below this |curvature| (1/m: a radius of 200 m) the road counts as straight.
pub const STRAIGHT_CURVATURE: f32 = 1.0 / 200.0;

/// Where on the road a failure happened: on the inside or the outside of a bend (by which
/// side of the road the car was on), or where the road runs straight.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Place {
    /// The inside of a bend (cutting the corner).
    Inside,
    /// The outside of a bend (running wide).
    Outside,
    /// |curvature| below [`STRAIGHT_CURVATURE`].
    Straight,
}

/// How an episode that did not succeed ended. Checked in this order: a crash first, then
/// swinging, then leaving the road.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Failure {
    /// Hit a rail, a barrier or a roadside prop, on that side of the road.
    Crash(Place),
    /// Left the road while swinging from side to side: at least [`OSCILLATION_REVERSALS`]
    /// steering reversals in its last [`OSCILLATION_WINDOW`] steps.
    Oscillation,
    /// Left the road on that side.
    OffRoad(Place),
    /// Neither crashed nor left the road, but ended before the step limit (the road ran out).
    Short,
}

/// Counts steering reversals (a change of the steering's sign, straight-ahead steps skipped)
/// over the last [`OSCILLATION_WINDOW`] steps.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Reversals {
    last_sign: i8,
    at: VecDeque<u32>,
}

impl Reversals {
    /// Counts step `step`'s steering.
    pub fn add(&mut self, step: u32, steer: f32) {
        let sign = if steer > 0.0 {
            1
        } else if steer < 0.0 {
            -1
        } else {
            0
        };
        if sign != 0 {
            if self.last_sign != 0 && sign != self.last_sign {
                self.at.push_back(step);
            }
            self.last_sign = sign;
        }
        while self
            .at
            .front()
            .is_some_and(|&s| s + OSCILLATION_WINDOW <= step)
        {
            self.at.pop_front();
        }
    }

    /// Reversals within the last [`OSCILLATION_WINDOW`] steps.
    pub fn recent(&self) -> u32 {
        self.at.len() as u32
    }
}

/// How the episode whose last step is `last` failed; `None` when it succeeded (ran to
/// `max_steps` without crashing or leaving the road). `curvature`: the road's where it ended
/// ([`Episode::curvature`](crate::Episode::curvature)); `reversals`: its steering reversals
/// in its last [`OSCILLATION_WINDOW`] steps.
pub fn failure(last: &StepInfo, curvature: f32, reversals: u32, max_steps: u32) -> Option<Failure> {
    if !last.terminated {
        return (last.step < max_steps).then_some(Failure::Short);
    }
    Some(if last.crashed {
        Failure::Crash(place(last, curvature))
    } else if reversals >= OSCILLATION_REVERSALS {
        Failure::Oscillation
    } else {
        Failure::OffRoad(place(last, curvature))
    })
}

/// Which side of the bend the car is on at `info`, where the road's curvature is
/// `curvature`: the side of the road's centre line it is on, against the way the road bends.
pub fn place(info: &StepInfo, curvature: f32) -> Place {
    if curvature.abs() < STRAIGHT_CURVATURE {
        return Place::Straight;
    }
    // The car's offset from the road's centre line, positive left; a bend to the left has
    // its inside on the left.
    let left = info.lateral_offset + OWN_LANE_D > 0.0;
    if left == (curvature > 0.0) {
        Place::Inside
    } else {
        Place::Outside
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::Pose;

    /// The last step of an episode that left the road `road_d` from the centre line.
    fn off_road(road_d: f32) -> StepInfo {
        StepInfo {
            step: 120,
            steer: 0.0,
            reward: 0.0,
            terminated: true,
            truncated: false,
            crashed: false,
            l: 0.0,
            r: 0.6,
            distance: 60.0,
            lateral_offset: road_d - OWN_LANE_D,
            speed: 6.0,
            barrier_gap: f32::INFINITY,
            pose: Pose {
                x: 0.0,
                y: 0.0,
                yaw: 0.0,
            },
        }
    }

    #[test]
    fn the_side_of_the_bend_decides_inside_or_outside() {
        use Failure::{Crash, OffRoad, Oscillation};
        use Place::{Inside, Outside, Straight};
        // A left bend (radius 20 m): off on the left is the inside, on the right the outside.
        assert_eq!(failure(&off_road(4.5), 0.05, 0, 500), Some(OffRoad(Inside)));
        assert_eq!(
            failure(&off_road(-4.5), 0.05, 0, 500),
            Some(OffRoad(Outside))
        );
        // A right bend: the other way round.
        assert_eq!(
            failure(&off_road(4.5), -0.05, 0, 500),
            Some(OffRoad(Outside))
        );
        assert_eq!(
            failure(&off_road(-4.5), -0.05, 0, 500),
            Some(OffRoad(Inside))
        );
        // Nearly straight.
        assert_eq!(
            failure(&off_road(-4.5), 0.001, 0, 500),
            Some(OffRoad(Straight))
        );
        // Swinging wins over leaving the road, a crash over both; a crash has its side too.
        assert_eq!(
            failure(&off_road(-4.5), 0.05, OSCILLATION_REVERSALS, 500),
            Some(Oscillation)
        );
        let crash = |d| StepInfo {
            crashed: true,
            ..off_road(d)
        };
        assert_eq!(
            failure(&crash(-4.5), 0.05, OSCILLATION_REVERSALS, 500),
            Some(Crash(Outside))
        );
        assert_eq!(failure(&crash(4.5), 0.05, 0, 500), Some(Crash(Inside)));
        assert_eq!(failure(&crash(4.5), 0.0, 0, 500), Some(Crash(Straight)));
    }

    #[test]
    fn success_is_no_failure_and_a_road_that_ran_out_is_short() {
        let done = StepInfo {
            terminated: false,
            truncated: true,
            step: 500,
            ..off_road(-1.75)
        };
        assert_eq!(failure(&done, 0.0, 0, 500), None);
        let short = StepInfo { step: 430, ..done };
        assert_eq!(failure(&short, 0.0, 0, 500), Some(Failure::Short));
    }

    #[test]
    fn reversals_are_counted_over_the_window_only() {
        let mut r = Reversals::default();
        // Left, straight, right, right, left: two reversals (straight ahead is skipped).
        for (step, steer) in [0.2, 0.0, -0.1, -0.2, 0.4].into_iter().enumerate() {
            r.add(step as u32, steer);
        }
        assert_eq!(r.recent(), 2);
        // A long steady stretch lets them age out.
        for step in 5..5 + OSCILLATION_WINDOW {
            r.add(step, 0.4);
        }
        assert_eq!(r.recent(), 0);
        // A swing every step for the window: a reversal at every step but its first.
        for step in 100..100 + OSCILLATION_WINDOW {
            r.add(step, if step % 2 == 0 { 0.4 } else { -0.4 });
        }
        assert_eq!(r.recent(), OSCILLATION_WINDOW - 1);
    }
}
