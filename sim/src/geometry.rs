//! Where the car's footprint lies: `l`, the fraction of it in the opposing lane, and `r`, the
//! fraction off the road, both in [0, 1].
//!
//! The footprint (a rectangle) is cut into thin slices across the car. The ends of each slice
//! are projected onto the centre line; along a slice the lateral coordinate `d` is linear (exact
//! on straight road, within millimetres on the tightest bend), so the share of the slice inside
//! each band of `d` has a closed form. `l` and `r` are the means over the slices.

use crate::track::{ROAD_HALF_WIDTH, Track};
use nalgebra::{Point2, Vector2};

/// Slices the footprint is cut into, along its length.
pub const SLICES: usize = 16;

/// Car footprint, metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    pub length: f32,
    pub width: f32,
}

/// `l` and `r` of one pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LaneFractions {
    /// Fraction of the footprint in the opposing lane, `d ∈ (0, 3.5]`.
    pub l: f32,
    /// Fraction of the footprint off the road, `|d| > 3.5`.
    pub r: f32,
}

/// Share of the segment from `d1` to `d2` (linear) that lies in `[lo, hi]`.
fn share_in(d1: f32, d2: f32, lo: f32, hi: f32) -> f32 {
    let (a, b) = if d1 <= d2 { (d1, d2) } else { (d2, d1) };
    if b - a < 1e-6 {
        return if a >= lo && a <= hi { 1.0 } else { 0.0 };
    }
    ((b.min(hi) - a.max(lo)).max(0.0) / (b - a)).clamp(0.0, 1.0)
}

/// `l` and `r` of a car at `pos` heading `yaw`; `hint` is the index of the segment its
/// centre projects onto (see [`Track::project`]).
pub fn lane_fractions(
    track: &Track,
    pos: Point2<f32>,
    yaw: f32,
    footprint: Footprint,
    hint: usize,
) -> LaneFractions {
    // The footprint's corners lie within half its diagonal of the centre: search that far
    // (in samples) around the centre's segment, and one more.
    let reach = 0.5 * footprint.length.hypot(footprint.width);
    let window = (reach / crate::track::SAMPLE_SPACING as f32).ceil() as usize + 2;
    let forward = Vector2::new(yaw.cos(), yaw.sin());
    let left = Vector2::new(-yaw.sin(), yaw.cos()) * (footprint.width / 2.0);
    let mut l = 0.0;
    let mut on_road = 0.0;
    for k in 0..SLICES {
        let u = footprint.length * ((k as f32 + 0.5) / SLICES as f32 - 0.5);
        let c = pos + forward * u;
        let d1 = track.project_near(c + left, hint, window).d;
        let d2 = track.project_near(c - left, hint, window).d;
        l += share_in(d1, d2, 0.0, ROAD_HALF_WIDTH);
        on_road += share_in(d1, d2, -ROAD_HALF_WIDTH, ROAD_HALF_WIDTH);
    }
    // A slice exactly on the centre line counts once, in the car's own lane.
    let n = SLICES as f32;
    LaneFractions {
        l: (l / n).clamp(0.0, 1.0),
        r: (1.0 - on_road / n).clamp(0.0, 1.0),
    }
}

/// Distance between the footprint and the nearest barrier face (rails: fences, guard rails,
/// walls), metres; negative when they overlap; `None` when no rail runs beside the car.
pub fn barrier_gap(
    track: &Track,
    pos: Point2<f32>,
    yaw: f32,
    footprint: Footprint,
    hint: usize,
) -> Option<f32> {
    let forward = Vector2::new(yaw.cos(), yaw.sin()) * (footprint.length / 2.0);
    let left = Vector2::new(-yaw.sin(), yaw.cos()) * (footprint.width / 2.0);
    let window = (footprint.length.hypot(footprint.width) / crate::track::SAMPLE_SPACING as f32)
        .ceil() as usize
        + 2;
    let corners = [
        pos + forward + left,
        pos + forward - left,
        pos - forward + left,
        pos - forward - left,
    ]
    .map(|c| track.project_near(c, hint, window));
    let (s_lo, s_hi) = corners
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.s), hi.max(p.s))
        });
    track
        .rails
        .iter()
        .filter(|rail| rail.s1 >= s_lo && rail.s0 <= s_hi)
        .map(|rail| {
            let sign = rail.side.sign();
            let reach = corners
                .iter()
                .map(|p| sign * p.d)
                .fold(f32::NEG_INFINITY, f32::max);
            rail.d_inner - reach
        })
        .reduce(f32::min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::config::TrackKind;

    const CAR: Footprint = Footprint {
        length: 4.5,
        width: 1.8,
    };

    fn at(track: &Track, s: f32, d: f32, yaw_offset: f32) -> LaneFractions {
        let (_, heading, _) = track.frame_at(s);
        lane_fractions(
            track,
            track.world(s, d),
            heading + yaw_offset,
            CAR,
            track.project(track.world(s, d), None).index,
        )
    }

    #[test]
    fn centred_in_own_lane_is_zero_zero() {
        for kind in TrackKind::ALL {
            let t = Track::generate(kind, 1, 300.0);
            for s in [10.0, 60.0, 90.0, 150.0, 250.0] {
                let f = at(&t, s, -1.75, 0.0);
                assert_eq!((f.l, f.r), (0.0, 0.0), "{kind} at s={s}");
            }
        }
    }

    #[test]
    fn straddling_the_centre_line_gives_half() {
        let t = Track::generate(TrackKind::Straight, 1, 300.0);
        let f = at(&t, 50.0, 0.0, 0.0);
        assert!((f.l - 0.5).abs() < 1e-4, "{f:?}");
        assert_eq!(f.r, 0.0);
        // A quarter of the width across.
        let f = at(&t, 50.0, -0.45, 0.0);
        assert!((f.l - 0.25).abs() < 1e-4, "{f:?}");
        // Entirely in the other lane.
        let f = at(&t, 50.0, 1.75, 0.0);
        assert!((f.l - 1.0).abs() < 1e-6 && f.r == 0.0, "{f:?}");
    }

    #[test]
    fn half_off_the_edge_gives_half() {
        let t = Track::generate(TrackKind::Straight, 1, 300.0);
        let f = at(&t, 50.0, -ROAD_HALF_WIDTH, 0.0);
        assert!((f.r - 0.5).abs() < 1e-4, "{f:?}");
        assert_eq!(f.l, 0.0);
        let f = at(&t, 50.0, ROAD_HALF_WIDTH, 0.0);
        assert!(
            (f.r - 0.5).abs() < 1e-4 && (f.l - 0.5).abs() < 1e-4,
            "{f:?}"
        );
        let f = at(&t, 50.0, -10.0, 0.0);
        assert_eq!((f.l, f.r), (0.0, 1.0));
    }

    #[test]
    fn a_car_across_the_road_is_split_by_area() {
        // Perpendicular to the road, centred on the centre line: half its length is in the
        // opposing lane, none of it off the road (4.5 m < 7 m).
        let t = Track::generate(TrackKind::Straight, 1, 300.0);
        let f = at(&t, 50.0, 0.0, std::f32::consts::FRAC_PI_2);
        assert!((f.l - 0.5).abs() < 1e-4 && f.r == 0.0, "{f:?}");
        // Centred on the right edge, perpendicular: half off the road.
        let f = at(&t, 50.0, -ROAD_HALF_WIDTH, std::f32::consts::FRAC_PI_2);
        assert!((f.r - 0.5).abs() < 1e-4 && f.l == 0.0, "{f:?}");
    }

    /// `l` and `r` by brute force: a dense grid of points over the footprint, each projected
    /// onto the whole centre line.
    fn brute_force(track: &Track, pos: Point2<f32>, yaw: f32) -> LaneFractions {
        let (nl, nw) = (90, 36);
        let forward = Vector2::new(yaw.cos(), yaw.sin());
        let left = Vector2::new(-yaw.sin(), yaw.cos());
        let (mut l, mut r) = (0, 0);
        for i in 0..nl {
            for j in 0..nw {
                let u = CAR.length * ((i as f32 + 0.5) / nl as f32 - 0.5);
                let v = CAR.width * ((j as f32 + 0.5) / nw as f32 - 0.5);
                let d = track.project(pos + forward * u + left * v, None).d;
                if d.abs() > ROAD_HALF_WIDTH {
                    r += 1;
                } else if d > 0.0 {
                    l += 1;
                }
            }
        }
        let n = (nl * nw) as f32;
        LaneFractions {
            l: l as f32 / n,
            r: r as f32 / n,
        }
    }

    #[test]
    fn fractions_match_brute_force_on_the_bend() {
        for kind in TrackKind::ALL {
            let t = Track::generate(kind, 2, 300.0);
            for s in (40..140).step_by(9) {
                for (d, yaw) in [
                    (-1.75, 0.0),
                    (0.0, 0.0),
                    (-3.5, 0.0),
                    (3.2, 0.3),
                    (-2.6, -0.5),
                ] {
                    let s = s as f32;
                    let (_, heading, _) = t.frame_at(s);
                    let pos = t.world(s, d);
                    let f = lane_fractions(&t, pos, heading + yaw, CAR, t.project(pos, None).index);
                    let b = brute_force(&t, pos, heading + yaw);
                    assert!(
                        (f.l - b.l).abs() < 0.01 && (f.r - b.r).abs() < 0.01,
                        "{kind} s={s} d={d} yaw={yaw}: {f:?} vs {b:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn barrier_gap_measures_to_the_rail_face() {
        let t = Track::generate(TrackKind::LeftTurn, 1, 300.0);
        // Guard rails at |d| = 3.55; a car centred at d = -1.75 (half width 0.9) is 0.9 m off.
        let p = t.world(30.0, -1.75);
        let (_, h, _) = t.frame_at(30.0);
        let g = barrier_gap(&t, p, h, CAR, t.project(p, None).index).unwrap();
        assert!((g - 0.9).abs() < 1e-3, "{g}");
        let p = t.world(30.0, 2.0);
        let g = barrier_gap(&t, p, h, CAR, t.project(p, None).index).unwrap();
        assert!((g - (3.55 - 2.9)).abs() < 1e-3, "{g}");
    }

    #[test]
    fn rails_beside_the_sidewalk_stay_beyond_the_recommended_margin() {
        // config/best.toml's barrier_margin (0.8 m) penalizes nothing on the road except the
        // left turn's guard rails: on the other tracks a car wholly on the road (|d| ≤ 2.6),
        // up to 0.3 rad off the road's heading, is more than 0.8 m from every rail (1.87 m at the
        // nearest on these tracks).
        for kind in [TrackKind::RightTurn, TrackKind::Curvy, TrackKind::Straight] {
            for seed in 0..4 {
                let t = Track::generate(kind, seed, 300.0);
                let mut nearest = f32::INFINITY;
                let mut s = 5.0;
                while s < t.length() - 5.0 {
                    let (_, heading, _) = t.frame_at(s);
                    for d in [-2.6, -1.75, 0.0, 1.75, 2.6] {
                        for yaw in [-0.3, 0.0, 0.3] {
                            let p = t.world(s, d);
                            if let Some(g) =
                                barrier_gap(&t, p, heading + yaw, CAR, t.project(p, None).index)
                            {
                                nearest = nearest.min(g);
                            }
                        }
                    }
                    s += 2.0;
                }
                assert!(
                    nearest.is_finite(),
                    "{kind} seed {seed}: no rail beside the road"
                );
                assert!(nearest > 0.8, "{kind} seed {seed}: a rail {nearest} m away");
            }
        }
        // The left turn's guard rails are nearer: 0.9 m from the own lane's centre (above).
    }

    #[test]
    fn share_in_closed_form() {
        assert_eq!(share_in(-1.0, 1.0, 0.0, 5.0), 0.5);
        assert_eq!(share_in(1.0, -1.0, 0.0, 5.0), 0.5);
        assert_eq!(share_in(2.0, 2.0, 0.0, 5.0), 1.0);
        assert_eq!(share_in(-2.0, -2.0, 0.0, 5.0), 0.0);
        assert!((share_in(4.0, 6.0, 0.0, 5.0) - 0.5).abs() < 1e-6);
    }
}
