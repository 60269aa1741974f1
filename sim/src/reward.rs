//! The paper's reward and episode rules.
//!
//! `R = 1` when the car is wholly in its own lane and on the road; otherwise
//! `R = 1 + α·l + β·r` with `α = (R_r − 1)·l`, `β = 4·(R_r − 1)·r`, `R_r = −5`, that is
//! `1 − 6l² − 24r²`, which reaches `R_r = −5` at `l = 1` or `r = 0.5`. A crash gives `R_r`.
//! Beyond those points the formula would fall below the crash penalty; the reward is clipped
//! at `R_r` there, so that nothing is worse than a crash.

pub use latentdrive_common::transition::MAX_STEP_REWARD;

/// The paper's `R_r`: the reward at the limit of the road, and of a crash.
pub const CRASH_REWARD: f32 = -5.0;

/// Fraction off-road at which the episode ends (the reward has reached `R_r` there).
pub const OFF_ROAD_LIMIT: f32 = 0.5;

/// The paper's reward for lane fraction `l`, off-road fraction `r` and a crash flag.
pub fn paper_reward(l: f32, r: f32, crashed: bool) -> f32 {
    if crashed {
        return CRASH_REWARD;
    }
    if l == 0.0 && r == 0.0 {
        return MAX_STEP_REWARD;
    }
    let alpha = (CRASH_REWARD - 1.0) * l;
    let beta = 4.0 * (CRASH_REWARD - 1.0) * r;
    (1.0 + alpha * l + beta * r).max(CRASH_REWARD)
}

/// The barrier-aware reward: the paper's reward minus `6·(1 − gap/margin)²` while the car is
/// within `margin` metres of a barrier (`gap` = distance between the footprint and the nearest
/// barrier face, `None` when there is none), clipped at the crash value. At contact the
/// penalty is 6, so the reward is already the crash value −5: there is no jump at impact.
/// Far from barriers it equals [`paper_reward`].
pub fn barrier_aware_reward(l: f32, r: f32, crashed: bool, gap: Option<f32>, margin: f32) -> f32 {
    let base = paper_reward(l, r, crashed);
    match gap {
        Some(g) if !crashed && g < margin => {
            let closeness = (1.0 - g.max(0.0) / margin).clamp(0.0, 1.0);
            (base - 6.0 * closeness * closeness).max(CRASH_REWARD)
        }
        _ => base,
    }
}

/// The optional shaping terms added to either reward: `lane_keeping · (offset / half_lane)²`
/// for the car centre's distance `offset` from its own lane's centre (a lane is `2·half_lane`
/// wide), and `steer_change_penalty · |Δsteer|` for the change of normalized steering since the
/// last step. Both are taken off `reward`, and the result is clipped at the crash value, so a
/// crash stays the worst outcome; with both weights 0 this returns `reward` unchanged.
pub fn shaped_reward(
    reward: f32,
    offset: f32,
    half_lane: f32,
    steer_change: f32,
    lane_keeping: f32,
    steer_change_penalty: f32,
) -> f32 {
    if lane_keeping == 0.0 && steer_change_penalty == 0.0 {
        return reward;
    }
    let x = offset / half_lane;
    (reward - lane_keeping * x * x - steer_change_penalty * steer_change.abs()).max(CRASH_REWARD)
}

/// Whether the episode ends (terminates) at this step: a crash, or half the car off the road.
/// The paper says "r > 0.5"; at exactly 0.5 its reward already equals the crash penalty, so the
/// episode ends there too (which makes "half off the road ends the episode" hold exactly).
pub fn terminates(r: f32, crashed: bool) -> bool {
    crashed || r >= OFF_ROAD_LIMIT
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_at_the_paper_points() {
        assert_eq!(paper_reward(0.0, 0.0, false), 1.0);
        assert_eq!(paper_reward(1.0, 0.0, false), -5.0);
        assert_eq!(paper_reward(0.0, 0.5, false), -5.0);
        assert_eq!(paper_reward(0.0, 0.0, true), -5.0);
        assert!((paper_reward(0.5, 0.0, false) - (1.0 - 6.0 * 0.25)).abs() < 1e-6);
        assert!((paper_reward(0.2, 0.1, false) - (1.0 - 6.0 * 0.04 - 24.0 * 0.01)).abs() < 1e-6);
        assert_eq!(
            paper_reward(1.0, 0.4, false),
            -5.0,
            "clipped at the crash penalty"
        );
    }

    #[test]
    fn reward_is_continuous_and_monotone_in_l_and_r() {
        let n = 10_000;
        let mut prev_l = paper_reward(0.0, 0.0, false);
        let mut prev_r = prev_l;
        for i in 1..=n {
            let x = i as f32 / n as f32;
            let rl = paper_reward(x, 0.0, false);
            let rr = paper_reward(0.0, x * 0.5, false);
            // Steepest slope: d/dl = 12 at l = 1, d/dr = 48·0.5 = 24 per unit r.
            assert!(
                (rl - prev_l).abs() <= 12.0 / n as f32 + 1e-5,
                "jump in l at {x}"
            );
            assert!(
                (rr - prev_r).abs() <= 12.0 / n as f32 + 1e-5,
                "jump in r at {x}"
            );
            assert!(rl <= prev_l && rr <= prev_r);
            prev_l = rl;
            prev_r = rr;
        }
    }

    #[test]
    fn barrier_aware_reward_is_the_papers_far_away_and_the_crash_value_at_contact() {
        for (l, r) in [(0.0, 0.0), (0.3, 0.0), (0.0, 0.2)] {
            assert_eq!(
                barrier_aware_reward(l, r, false, None, 2.0),
                paper_reward(l, r, false)
            );
            assert_eq!(
                barrier_aware_reward(l, r, false, Some(2.0), 2.0),
                paper_reward(l, r, false)
            );
            assert_eq!(
                barrier_aware_reward(l, r, false, Some(7.0), 2.0),
                paper_reward(l, r, false)
            );
        }
        assert_eq!(
            barrier_aware_reward(0.0, 0.0, false, Some(0.0), 2.0),
            CRASH_REWARD
        );
        assert_eq!(
            barrier_aware_reward(0.0, 0.0, false, Some(1.0), 2.0),
            1.0 - 6.0 * 0.25
        );
        assert_eq!(
            barrier_aware_reward(0.0, 0.0, true, Some(1.0), 2.0),
            CRASH_REWARD
        );
        // Its slope is at most 12/margin per metre of gap.
        let mut prev = barrier_aware_reward(0.0, 0.0, false, Some(2.0), 2.0);
        for k in 1..=2000 {
            let g = 2.0 - k as f32 * 0.001;
            let now = barrier_aware_reward(0.0, 0.0, false, Some(g), 2.0);
            assert!((now - prev).abs() <= 12.0 / 2.0 * 0.001 + 1e-5);
            assert!(now <= prev);
            prev = now;
        }
    }

    #[test]
    fn shaping_terms_are_exact_and_off_by_default() {
        for r in [1.0, 0.3, -5.0] {
            assert_eq!(shaped_reward(r, 1.2, 1.75, 0.4, 0.0, 0.0), r);
        }
        assert_eq!(shaped_reward(1.0, 0.0, 1.75, 0.0, 1.0, 1.0), 1.0);
        let half = shaped_reward(1.0, 0.875, 1.75, 0.0, 2.0, 0.0);
        assert!((half - (1.0 - 2.0 * 0.25)).abs() < 1e-6, "{half}");
        let left = shaped_reward(1.0, -0.875, 1.75, 0.0, 2.0, 0.0);
        assert_eq!(half, left, "symmetric in the offset");
        let jerk = shaped_reward(1.0, 0.0, 1.75, -0.4, 0.0, 0.5);
        assert!((jerk - 0.8).abs() < 1e-6, "{jerk}");
        assert_eq!(
            shaped_reward(-4.0, 3.0, 1.75, 0.8, 6.0, 6.0),
            CRASH_REWARD,
            "never below a crash"
        );
    }

    #[test]
    fn episode_ends_on_crash_or_half_off() {
        assert!(terminates(0.0, true));
        assert!(terminates(0.5, false));
        assert!(terminates(0.7, false));
        assert!(!terminates(0.49, false));
    }

    /// The learner's divergence check bounds Q by `MAX_STEP_REWARD / (1 − γ)`: no reward, shaped
    /// or not, may exceed it, and the in-lane reward reaches it.
    #[test]
    fn no_step_reward_exceeds_the_bound_the_learner_checks_q_against() {
        assert_eq!(paper_reward(0.0, 0.0, false), MAX_STEP_REWARD);
        let mut top = f32::NEG_INFINITY;
        for i in 0..=20 {
            let l = i as f32 / 20.0;
            for j in 0..=10 {
                let r = j as f32 / 20.0;
                for gap in [None, Some(0.0), Some(0.3), Some(0.79), Some(5.0)] {
                    for crashed in [false, true] {
                        let base = barrier_aware_reward(l, r, crashed, gap, 0.8);
                        for (offset, dsteer) in [(0.0, 0.0), (0.5, -0.3), (-1.7, 1.0)] {
                            let v = shaped_reward(base, offset, 1.75, dsteer, 1.0, 1.0);
                            assert!(v <= MAX_STEP_REWARD, "{v} at l {l} r {r} gap {gap:?}");
                            top = top.max(v).max(paper_reward(l, r, crashed));
                        }
                    }
                }
            }
        }
        assert_eq!(top, MAX_STEP_REWARD);
    }
}
