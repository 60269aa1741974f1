//! Tracks generated from a seed: a centre line sampled every half metre, two 3.5 m lanes
//! (right-hand traffic), sidewalks, rails (fences, barriers, walls) and props along the road.
//!
//! Road coordinates: `s` is the arc length along the centre line, `d` the signed lateral
//! distance from it, positive to the left of the driving direction. The car's own lane is
//! `d ∈ [-3.5, 0]`, the opposing lane `d ∈ [0, 3.5]`, the road `|d| ≤ 3.5`.

use latentdrive_common::{Class, Rng, config::TrackKind};
use nalgebra::{Point2, Vector2};

/// Width of one lane, metres.
pub const LANE_WIDTH: f32 = 3.5;
/// Half the road's width (two lanes), metres.
pub const ROAD_HALF_WIDTH: f32 = LANE_WIDTH;
/// Width of the sidewalk beyond each road edge, metres.
pub const SIDEWALK_WIDTH: f32 = 2.5;
/// Height of the kerb (sidewalk above road), metres.
pub const KERB_HEIGHT: f32 = 0.15;
/// Centre-line sample spacing, metres.
pub const SAMPLE_SPACING: f64 = 0.5;
/// Where the car starts, metres along the centre line.
pub const START_S: f32 = 8.0;
/// Road visible beyond the last step an episode can reach, metres.
const VIEW_MARGIN: f64 = 120.0;
/// Half-width of the index window searched by a hinted projection (in samples).
const SEARCH_WINDOW: usize = 48;
/// Metres either side of a point over which [`Track::curvature_at`] measures the heading's turn.
pub const CURVATURE_SPAN: f32 = 4.0;

/// Which side of the road something stands on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    /// +1 for left (positive `d`), -1 for right.
    pub fn sign(self) -> f32 {
        match self {
            Side::Left => 1.0,
            Side::Right => -1.0,
        }
    }
}

/// A continuous structure parallel to the road: a fence, a barrier or a wall. It occupies
/// `|d| ∈ [d_inner, d_inner + thickness]` on its side for `s ∈ [s0, s1]`; it is solid.
#[derive(Clone, Debug, PartialEq)]
pub struct Rail {
    pub class: Class,
    pub side: Side,
    pub d_inner: f32,
    pub thickness: f32,
    pub height: f32,
    pub s0: f32,
    pub s1: f32,
    pub color: [u8; 3],
}

/// What a prop is; decides its mesh, its class(es) and its collision shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PropKind {
    Building,
    Tree,
    Bush,
    StreetLight,
    Sign,
    Pedestrian,
    ParkedCar,
}

/// A solid object beside the road. `length` runs along `yaw`, `width` across it.
#[derive(Clone, Debug, PartialEq)]
pub struct Prop {
    pub kind: PropKind,
    pub pos: Point2<f32>,
    pub yaw: f32,
    pub length: f32,
    pub width: f32,
    pub height: f32,
    pub color: [u8; 3],
    /// Arc length of the nearest centre-line point (for chunking the mesh).
    pub s: f32,
}

/// A point projected onto the centre line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Arc length, metres.
    pub s: f32,
    /// Signed lateral distance, metres, positive to the left.
    pub d: f32,
    /// Index of the centre-line segment the point projects onto.
    pub index: usize,
}

/// A generated track.
#[derive(Clone, Debug)]
pub struct Track {
    pub kind: TrackKind,
    pub seed: u64,
    /// Centre-line samples.
    pub points: Vec<Point2<f32>>,
    /// Heading (radians, counter-clockwise from +x) at each sample.
    pub headings: Vec<f32>,
    /// Arc length at each sample.
    pub s: Vec<f32>,
    pub rails: Vec<Rail>,
    pub props: Vec<Prop>,
    /// Dashed (true) or solid centre line.
    pub dashed_centre: bool,
}

enum Piece {
    Straight(f64),
    /// Signed angle: positive turns left.
    Arc {
        radius: f64,
        angle: f64,
    },
}

impl Track {
    /// Builds the track of `kind` for `seed`, long enough for an episode of `min_drive` metres
    /// starting at [`START_S`]. The same arguments always give the same track.
    pub fn generate(kind: TrackKind, seed: u64, min_drive: f32) -> Track {
        let mut rng = Rng::stream(seed, kind as u64 + 1);
        let need = START_S as f64 + min_drive as f64 + VIEW_MARGIN;
        let pieces = layout(kind, &mut rng, need);
        let (points, headings) = sample(&pieces);
        let mut s = Vec::with_capacity(points.len());
        let mut acc = 0.0f64;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                acc += (p - points[i - 1]).norm();
            }
            s.push(acc as f32);
        }
        let mut track = Track {
            kind,
            seed,
            points: points
                .iter()
                .map(|p| Point2::new(p.x as f32, p.y as f32))
                .collect(),
            headings: headings.iter().map(|&h| h as f32).collect(),
            s,
            rails: Vec::new(),
            props: Vec::new(),
            dashed_centre: rng.chance(0.7),
        };
        let mut scenery = Rng::stream(seed, 100 + kind as u64);
        track.rails = rails(&track, &mut scenery);
        track.props = props(&track, &mut scenery);
        track
    }

    /// Total centre-line length, metres.
    pub fn length(&self) -> f32 {
        *self.s.last().unwrap_or(&0.0)
    }

    /// Point, heading and left normal at arc length `s` (clamped to the track).
    pub fn frame_at(&self, s: f32) -> (Point2<f32>, f32, Vector2<f32>) {
        let s = s.clamp(0.0, self.length());
        let i = match self.s.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(self.points.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.points.len() - 2),
        };
        let seg = self.s[i + 1] - self.s[i];
        let t = if seg > 0.0 {
            (s - self.s[i]) / seg
        } else {
            0.0
        };
        let p = self.points[i] + (self.points[i + 1] - self.points[i]) * t;
        let dir = self.points[i + 1] - self.points[i];
        let heading = dir.y.atan2(dir.x);
        (p, heading, Vector2::new(-heading.sin(), heading.cos()))
    }

    /// Signed curvature of the centre line around arc length `s`, 1/m, positive where the
    /// road bends left: the heading's change over [`CURVATURE_SPAN`] metres either side of
    /// `s` (clamped to the track), over their length.
    pub fn curvature_at(&self, s: f32) -> f32 {
        let (a, b) = (
            (s - CURVATURE_SPAN).max(0.0),
            (s + CURVATURE_SPAN).min(self.length()),
        );
        if b - a <= f32::EPSILON {
            return 0.0;
        }
        let (h0, h1) = (self.frame_at(a).1, self.frame_at(b).1);
        let turn = (h1 - h0 + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU)
            - std::f32::consts::PI;
        turn / (b - a)
    }

    /// World position of road coordinates `(s, d)`.
    pub fn world(&self, s: f32, d: f32) -> Point2<f32> {
        let (p, _, n) = self.frame_at(s);
        p + n * d
    }

    /// Projects `p` onto the centre line. With a `hint` (a segment index near the answer, for
    /// example the car's previous one) only nearby segments are searched, which is both faster
    /// and right where the road passes near itself; without one, all are.
    pub fn project(&self, p: Point2<f32>, hint: Option<usize>) -> Projection {
        match hint {
            Some(h) => self.project_near(p, h, SEARCH_WINDOW),
            None => self.project_range(p, 0, self.points.len() - 2),
        }
    }

    /// Projects `p` onto the segments within `window` samples of `hint`.
    pub fn project_near(&self, p: Point2<f32>, hint: usize, window: usize) -> Projection {
        let last = self.points.len() - 2;
        self.project_range(p, hint.saturating_sub(window), (hint + window).min(last))
    }

    fn project_range(&self, p: Point2<f32>, lo: usize, hi: usize) -> Projection {
        let last = self.points.len() - 2;
        let mut best = Projection {
            s: 0.0,
            d: f32::INFINITY,
            index: lo,
        };
        let mut best_dist2 = f32::INFINITY;
        for i in lo..=hi {
            let a = self.points[i];
            let ab = self.points[i + 1] - a;
            let len2 = ab.norm_squared();
            let mut t = (p - a).dot(&ab) / len2;
            // The first and last segments extend beyond the track's ends.
            if i > 0 {
                t = t.max(0.0);
            }
            if i < last {
                t = t.min(1.0);
            }
            let q = a + ab * t;
            let dist2 = (p - q).norm_squared();
            if dist2 < best_dist2 {
                best_dist2 = dist2;
                let cross = ab.x * (p.y - q.y) - ab.y * (p.x - q.x);
                let dist = dist2.sqrt();
                best = Projection {
                    s: self.s[i] + t * len2.sqrt(),
                    d: if cross >= 0.0 { dist } else { -dist },
                    index: i,
                };
            }
        }
        best
    }

    /// Smallest distance from `p` to segments `lo..=hi`, not extended past their ends.
    fn segment_distance(&self, p: Point2<f32>, lo: usize, hi: usize) -> f32 {
        (lo..=hi)
            .map(|i| {
                let (a, b) = (self.points[i], self.points[i + 1]);
                let ab = b - a;
                let t = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
                (p - (a + ab * t)).norm()
            })
            .fold(f32::INFINITY, f32::min)
    }

    /// Whether `p` is at least `clear` metres from every part of the centre line. A coarse
    /// pass over every 8th sample (4 m apart, so no point of the line is more than 2 m from
    /// one) settles most points; the rest are projected near their closest coarse sample.
    pub fn is_clear(&self, p: Point2<f32>, clear: f32) -> bool {
        const STEP: usize = 8;
        let slack = SAMPLE_SPACING as f32 * STEP as f32 / 2.0;
        let last = self.points.len() - 1;
        (0..=last)
            .step_by(STEP)
            .chain(std::iter::once(last))
            .filter(|&i| (self.points[i] - p).norm() < clear + slack)
            .all(|i| {
                self.segment_distance(p, i.saturating_sub(STEP), (i + STEP).min(last - 1)) >= clear
            })
    }

    /// Smallest distance from `p` to the centre line (all of it, not extended past its ends).
    pub fn distance_to_centre(&self, p: Point2<f32>) -> f32 {
        self.segment_distance(p, 0, self.points.len() - 2)
    }

    /// Indices of the centre-line samples worth a mesh vertex: where the heading has turned by
    /// more than 5° (a 1.5 cm sagitta on the tightest bend) or 8 m have passed since the last one, plus both ends.
    pub fn stations(&self) -> Vec<usize> {
        let mut out = vec![0];
        let mut last = 0;
        for i in 1..self.points.len() - 1 {
            let dh = wrap_angle(self.headings[i] - self.headings[last]).abs();
            if dh > 0.087 || self.s[i] - self.s[last] >= 8.0 {
                out.push(i);
                last = i;
            }
        }
        out.push(self.points.len() - 1);
        out
    }
}

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let mut a = a % std::f32::consts::TAU;
    if a > std::f32::consts::PI {
        a -= std::f32::consts::TAU;
    } else if a <= -std::f32::consts::PI {
        a += std::f32::consts::TAU;
    }
    a
}

fn layout(kind: TrackKind, rng: &mut Rng, need: f64) -> Vec<Piece> {
    use std::f64::consts::{FRAC_PI_2, PI};
    match kind {
        TrackKind::Straight => vec![Piece::Straight(need)],
        TrackKind::RightTurn | TrackKind::LeftTurn => {
            let sign = if kind == TrackKind::LeftTurn {
                1.0
            } else {
                -1.0
            };
            let before = rng.range(45.0, 75.0);
            let radius = rng.range(16.0, 24.0);
            let angle = FRAC_PI_2 * rng.range(0.95, 1.05);
            one_bend(before, radius, sign * angle, need)
        }
        TrackKind::Hairpin => {
            let sign = random_sign(rng);
            let before = rng.range(45.0, 75.0);
            let radius = rng.range(HAIRPIN_RADIUS.0, HAIRPIN_RADIUS.1);
            let angle = rng.range(150f64.to_radians(), PI);
            one_bend(before, radius, sign * angle, need)
        }
        TrackKind::SBend => s_bend(rng, need),
        TrackKind::Curvy => curvy(rng, need),
        TrackKind::Random | TrackKind::Town => winding(kind, rng, need),
    }
}

/// A straight of `before`, one bend (signed `angle`: positive turns left), and a straight
/// to the track's length (at least 40 m).
fn one_bend(before: f64, radius: f64, angle: f64, need: f64) -> Vec<Piece> {
    let used = before + radius * angle.abs();
    vec![
        Piece::Straight(before),
        Piece::Arc { radius, angle },
        Piece::Straight((need - used).max(40.0)),
    ]
}

/// +1 or -1, evenly.
fn random_sign(rng: &mut Rng) -> f64 {
    if rng.chance(0.5) { 1.0 } else { -1.0 }
}

/// A straight, a 60–100° bend either way, a straight of up to 15 m, a bend the other way, a
/// straight.
fn s_bend(rng: &mut Rng, need: f64) -> Vec<Piece> {
    let sign = random_sign(rng);
    let mut used = rng.range(40.0, 70.0);
    let mut pieces = vec![Piece::Straight(used)];
    for (k, between) in [(sign, rng.range(0.0, 15.0)), (-sign, 0.0)] {
        let radius = rng.range(18.0, 35.0);
        let angle = rng.range(60f64.to_radians(), 100f64.to_radians());
        pieces.push(Piece::Arc {
            radius,
            angle: k * angle,
        });
        used += radius * angle;
        if between > 0.5 {
            pieces.push(Piece::Straight(between));
            used += between;
        }
    }
    pieces.push(Piece::Straight((need - used).max(40.0)));
    pieces
}

/// Alternating bends of random radius (25–60 m) and angle, the heading kept within ±100°.
fn curvy(rng: &mut Rng, need: f64) -> Vec<Piece> {
    let mut pieces = Vec::new();
    let mut used = rng.range(20.0, 35.0);
    pieces.push(Piece::Straight(used));
    let mut heading = 0.0f64;
    let mut sign = random_sign(rng);
    while used < need {
        let radius = rng.range(25.0, 60.0);
        let mut angle = sign * rng.range(0.35, 1.0);
        // Keep the overall heading within ±100° so that the road never folds back.
        if (heading + angle).abs() > 1.75 {
            angle = -angle;
        }
        heading += angle;
        pieces.push(Piece::Arc { radius, angle });
        used += radius * angle.abs();
        let straight = rng.range(0.0, 25.0);
        if straight > 5.0 {
            pieces.push(Piece::Straight(straight));
            used += straight;
        }
        sign = if rng.chance(0.8) { -sign } else { sign };
    }
    pieces
}

/// Radii of the random road's bends, metres.
pub const RANDOM_RADIUS: (f64, f64) = (12.0, 60.0);
/// Radii of the hairpin's bend, metres.
pub const HAIRPIN_RADIUS: (f64, f64) = (14.0, 18.0);
/// Apart from its neighbouring stretch, no part of a road comes closer to another than this
/// (centre line to centre line, metres): two roads with their sidewalks and a gap.
pub const FOLD_CLEARANCE: f32 = 2.0 * (ROAD_HALF_WIDTH + SIDEWALK_WIDTH) + 6.0;
/// Arc length within which two parts of a road are neighbours (a hairpin's legs are not).
const NEIGHBOURS: f32 = 30.0;
/// Layouts of a winding family tried before one that keeps clear of itself is taken.
const WINDING_TRIES: usize = 64;

/// A random road or a town's corners: bends both ways (the first two of opposite turn), the
/// overall heading kept within ±150°, and no part of the road near another
/// ([`FOLD_CLEARANCE`]); a layout that folds onto itself is drawn again (from the same
/// generator, so the seed still decides it), and after [`WINDING_TRIES`] the gentlest form
/// (alternating bends) is taken.
fn winding(kind: TrackKind, rng: &mut Rng, need: f64) -> Vec<Piece> {
    for attempt in 0..=WINDING_TRIES {
        let alternate = attempt == WINDING_TRIES;
        let pieces = winding_once(kind, rng, need, alternate);
        let (points, _) = sample(&pieces);
        let points: Vec<Point2<f32>> = points
            .iter()
            .map(|p| Point2::new(p.x as f32, p.y as f32))
            .collect();
        if alternate || closest_approach(&points) >= FOLD_CLEARANCE {
            return pieces;
        }
    }
    unreachable!("the last attempt is always taken")
}

fn winding_once(kind: TrackKind, rng: &mut Rng, need: f64, alternate: bool) -> Vec<Piece> {
    let mut pieces = Vec::new();
    let mut used = rng.range(20.0, 40.0);
    pieces.push(Piece::Straight(used));
    let mut heading = 0.0f64;
    let mut sign = random_sign(rng);
    let mut bends = 0;
    while used < need {
        let (radius, mut angle, straight) = match kind {
            TrackKind::Town => (
                rng.range(14.0, 22.0),
                std::f64::consts::FRAC_PI_2 * rng.range(0.95, 1.05),
                rng.range(25.0, 60.0),
            ),
            _ => (
                rng.range(RANDOM_RADIUS.0, RANDOM_RADIUS.1),
                rng.range(0.3, 1.7),
                rng.range(0.0, 30.0),
            ),
        };
        angle *= sign;
        if (heading + angle).abs() > 2.62 {
            angle = -angle;
        }
        heading += angle;
        pieces.push(Piece::Arc { radius, angle });
        used += radius * angle.abs();
        if straight > 5.0 {
            pieces.push(Piece::Straight(straight));
            used += straight;
        }
        bends += 1;
        // The second bend turns the other way, so both directions are always there.
        let flip = alternate || bends == 1 || rng.chance(0.6);
        sign = if flip {
            -angle.signum()
        } else {
            angle.signum()
        };
    }
    pieces
}

/// The smallest distance between two centre-line samples that are not neighbours (more than
/// [`NEIGHBOURS`] metres of road apart), sampled every 2 m.
fn closest_approach(points: &[Point2<f32>]) -> f32 {
    let step = (2.0 / SAMPLE_SPACING) as usize;
    let gap = (NEIGHBOURS as f64 / SAMPLE_SPACING) as usize;
    let mut best = f32::INFINITY;
    for i in (0..points.len()).step_by(step) {
        for j in (i + gap..points.len()).step_by(step) {
            best = best.min((points[i] - points[j]).norm());
        }
    }
    best
}

fn sample(pieces: &[Piece]) -> (Vec<Point2<f64>>, Vec<f64>) {
    let mut p = Point2::new(0.0f64, 0.0);
    let mut h = 0.0f64;
    let mut points = vec![p];
    let mut headings = vec![h];
    for piece in pieces {
        match *piece {
            Piece::Straight(len) => {
                let n = (len / SAMPLE_SPACING).ceil().max(1.0) as usize;
                let step = len / n as f64;
                for _ in 0..n {
                    p += Vector2::new(h.cos(), h.sin()) * step;
                    points.push(p);
                    headings.push(h);
                }
            }
            Piece::Arc { radius, angle } => {
                let n = (radius * angle.abs() / SAMPLE_SPACING).ceil().max(1.0) as usize;
                let dh = angle / n as f64;
                let chord = 2.0 * radius * (dh.abs() / 2.0).sin();
                for _ in 0..n {
                    let mid = h + dh / 2.0;
                    p += Vector2::new(mid.cos(), mid.sin()) * chord;
                    h += dh;
                    points.push(p);
                    headings.push(h);
                }
            }
        }
    }
    (points, headings)
}

fn grey(rng: &mut Rng, lo: f64, hi: f64) -> [u8; 3] {
    let v = rng.range(lo, hi) as u8;
    [v, v, v]
}

fn jitter(rng: &mut Rng, base: [u8; 3], amount: f64) -> [u8; 3] {
    base.map(|c| (c as f64 + rng.range(-amount, amount)).clamp(0.0, 255.0) as u8)
}

/// Stretches of `[0, len)` alternately covered and free, each between `lo` and `hi` long.
fn stretches(rng: &mut Rng, len: f32, lo: f64, hi: f64, p_cover: f64) -> Vec<(f32, f32)> {
    let mut out = Vec::new();
    let mut s = 0.0f32;
    while s < len {
        let l = rng.range(lo, hi) as f32;
        if rng.chance(p_cover) {
            out.push((s, (s + l).min(len)));
        }
        s += l;
    }
    out
}

/// A guard rail right at the road's edge on `side` from `s0` to `s1`.
fn guard_rail(side: Side, s0: f32, s1: f32) -> Rail {
    Rail {
        class: Class::Fence,
        side,
        d_inner: ROAD_HALF_WIDTH + 0.05,
        thickness: 0.25,
        height: 0.9,
        s0,
        s1,
        color: [178, 180, 184],
    }
}

/// The arc-length span of a track's turning part (first to last sample whose heading differs
/// from the start's and the end's) and the sign of its total turn (+1 left).
fn bend_span(track: &Track) -> (f32, f32, f32) {
    let (h0, h1) = (track.headings[0], *track.headings.last().unwrap_or(&0.0));
    let first = track.headings.iter().position(|&h| h != h0).unwrap_or(0);
    let last = track.headings.iter().rposition(|&h| h != h1).unwrap_or(0);
    (track.s[first], track.s[last], (h1 - h0).signum())
}

fn rails(track: &Track, rng: &mut Rng) -> Vec<Rail> {
    let len = track.length();
    let mut rails = Vec::new();
    for side in [Side::Left, Side::Right] {
        match track.kind {
            // Guard rails right at the road edge along the whole track: the paper's case, where
            // driving straight out of the turn meets the barrier before leaving the road.
            TrackKind::LeftTurn => rails.push(guard_rail(side, 0.0, len)),
            // A hairpin's outer edge is railed through the bend.
            TrackKind::Hairpin => {
                let (s0, s1, turn) = bend_span(track);
                if side.sign() == -turn {
                    rails.push(guard_rail(side, (s0 - 10.0).max(0.0), (s1 + 10.0).min(len)));
                }
            }
            TrackKind::Random | TrackKind::Town => {
                for (s0, s1) in stretches(rng, len, 30.0, 90.0, 0.4) {
                    rails.push(guard_rail(side, s0, s1));
                }
            }
            _ => {}
        }
        let outer = ROAD_HALF_WIDTH + SIDEWALK_WIDTH;
        for (s0, s1) in stretches(rng, len, 15.0, 45.0, 0.35) {
            rails.push(Rail {
                class: Class::Fence,
                side,
                d_inner: outer + 0.1,
                thickness: 0.08,
                height: rng.range(1.0, 1.6) as f32,
                s0,
                s1,
                color: jitter(rng, [130, 110, 85], 25.0),
            });
        }
        for (s0, s1) in stretches(rng, len, 15.0, 40.0, 0.3) {
            rails.push(Rail {
                class: Class::Wall,
                side,
                d_inner: outer + 0.4,
                thickness: 0.35,
                height: rng.range(1.2, 2.6) as f32,
                s0,
                s1,
                color: jitter(rng, [165, 150, 135], 25.0),
            });
        }
    }
    rails
}

/// Whether every corner keeps at least `clear` metres from every part of the centre line.
fn clear_of_road(track: &Track, corners: &[Point2<f32>], clear: f32) -> bool {
    corners.iter().all(|c| track.is_clear(*c, clear))
}

fn footprint(pos: Point2<f32>, yaw: f32, length: f32, width: f32) -> [Point2<f32>; 5] {
    let f = Vector2::new(yaw.cos(), yaw.sin()) * (length / 2.0);
    let n = Vector2::new(-yaw.sin(), yaw.cos()) * (width / 2.0);
    [pos, pos + f + n, pos + f - n, pos - f + n, pos - f - n]
}

// Long because the props are drawn from one random stream in a fixed order: every track, and
// with it every recorded evaluation, depends on that order, which a split would hide.
fn props(track: &Track, rng: &mut Rng) -> Vec<Prop> {
    let len = track.length();
    let sidewalk_in = ROAD_HALF_WIDTH;
    let sidewalk_out = ROAD_HALF_WIDTH + SIDEWALK_WIDTH;
    let mut props = Vec::new();
    let place = |props: &mut Vec<Prop>,
                 kind: PropKind,
                 s: f32,
                 d: f32,
                 yaw_offset: f32,
                 size: (f32, f32, f32),
                 color: [u8; 3],
                 clear: f32| {
        let (p, heading, n) = track.frame_at(s);
        let pos = p + n * d;
        let yaw = heading + yaw_offset;
        if clear_of_road(track, &footprint(pos, yaw, size.0, size.1), clear) {
            props.push(Prop {
                kind,
                pos,
                yaw,
                length: size.0,
                width: size.1,
                height: size.2,
                color,
                s,
            });
        }
    };
    for side in [Side::Left, Side::Right] {
        let sign = side.sign();
        // Buildings, trees and bushes behind the sidewalk, parked cars in the gaps.
        let mut s = rng.range(-5.0, 10.0) as f32;
        while s < len {
            let roll = rng.f64();
            if roll < 0.5 {
                let along = rng.range(8.0, 20.0) as f32;
                let depth = rng.range(8.0, 16.0) as f32;
                let setback = rng.range(10.0, 14.0) as f32;
                let height = rng.range(6.0, 24.0) as f32;
                let base = *rng.pick(&BUILDING_COLOURS);
                let color = jitter(rng, base, 18.0);
                place(
                    &mut props,
                    PropKind::Building,
                    s + along / 2.0,
                    sign * (setback + depth / 2.0),
                    0.0,
                    (along, depth, height),
                    color,
                    setback - 0.5,
                );
                s += along + rng.range(1.0, 8.0) as f32;
            } else if roll < 0.8 {
                let crown = rng.range(1.5, 3.0) as f32;
                let height = rng.range(4.0, 9.0) as f32;
                let d = rng.range(7.5, 10.0) as f32;
                let color = jitter(rng, [60, 105, 45], 20.0);
                place(
                    &mut props,
                    PropKind::Tree,
                    s,
                    sign * d,
                    0.0,
                    (crown * 2.0, crown * 2.0, height),
                    color,
                    6.2,
                );
                s += rng.range(4.0, 10.0) as f32;
            } else if roll < 0.9 {
                let along = rng.range(2.0, 6.0) as f32;
                let color = jitter(rng, [70, 115, 50], 20.0);
                place(
                    &mut props,
                    PropKind::Bush,
                    s + along / 2.0,
                    sign * rng.range(7.2, 8.5) as f32,
                    0.0,
                    (along, 1.2, rng.range(0.8, 1.5) as f32),
                    color,
                    6.3,
                );
                s += along + rng.range(1.0, 4.0) as f32;
            } else {
                let color = *rng.pick(&CAR_COLOURS);
                place(
                    &mut props,
                    PropKind::ParkedCar,
                    s + 2.3,
                    sign * rng.range(7.6, 8.4) as f32,
                    if rng.chance(0.5) {
                        0.0
                    } else {
                        std::f32::consts::PI
                    },
                    (4.5, 1.8, 1.5),
                    jitter(rng, color, 10.0),
                    6.2,
                );
                s += 5.0 + rng.range(0.5, 3.0) as f32;
            }
        }
        // Street lights on the sidewalk.
        let mut s = rng.range(0.0, 30.0) as f32;
        while s < len {
            place(
                &mut props,
                PropKind::StreetLight,
                s,
                sign * (sidewalk_out - 0.4),
                0.0,
                (0.2, 0.2, rng.range(5.5, 7.0) as f32),
                grey(rng, 90.0, 120.0),
                sidewalk_out - 0.6,
            );
            s += rng.range(25.0, 40.0) as f32;
        }
        // Traffic signs, facing the traffic of their side.
        let mut s = rng.range(10.0, 50.0) as f32;
        while s < len {
            let color = *rng.pick(&SIGN_COLOURS);
            place(
                &mut props,
                PropKind::Sign,
                s,
                sign * (sidewalk_in + 0.9),
                0.0,
                (0.1, 0.8, rng.range(2.2, 2.8) as f32),
                color,
                sidewalk_in + 0.4,
            );
            s += rng.range(40.0, 90.0) as f32;
        }
        // Pedestrians standing on the sidewalk.
        let mut s = rng.range(5.0, 30.0) as f32;
        while s < len {
            let base = *rng.pick(&CLOTHES_COLOURS);
            let color = jitter(rng, base, 30.0);
            place(
                &mut props,
                PropKind::Pedestrian,
                s,
                sign * rng.range(sidewalk_in as f64 + 0.8, sidewalk_out as f64 - 0.5) as f32,
                rng.range(0.0, std::f64::consts::TAU) as f32,
                (0.45, 0.45, rng.range(1.6, 1.9) as f32),
                color,
                sidewalk_in + 0.5,
            );
            s += rng.range(12.0, 35.0) as f32;
        }
    }
    props
}

const BUILDING_COLOURS: [[u8; 3]; 6] = [
    [150, 140, 130],
    [170, 120, 95],
    [120, 125, 135],
    [190, 180, 160],
    [140, 100, 80],
    [105, 110, 115],
];
const CAR_COLOURS: [[u8; 3]; 6] = [
    [170, 25, 30],
    [30, 60, 150],
    [210, 210, 215],
    [30, 30, 35],
    [90, 95, 100],
    [200, 160, 40],
];
const SIGN_COLOURS: [[u8; 3]; 3] = [[200, 30, 30], [30, 80, 190], [230, 190, 30]];
const CLOTHES_COLOURS: [[u8; 3]; 5] = [
    [40, 50, 90],
    [150, 40, 40],
    [60, 60, 60],
    [180, 160, 120],
    [50, 110, 70],
];

#[cfg(test)]
mod tests {
    use super::*;

    /// `the_original_families_tracks_are_unchanged`'s digests, taken before the new families.
    const ORIGINAL_DIGESTS: [u64; 4] = [
        3696360067816691933,
        10231128339795704971,
        3615012157427420403,
        7582461948589953201,
    ];

    #[test]
    fn same_seed_same_track_other_seed_other_track() {
        for kind in TrackKind::ALL {
            let a = Track::generate(kind, 3, 300.0);
            let b = Track::generate(kind, 3, 300.0);
            assert_eq!(a.points, b.points, "{kind}");
            assert_eq!(a.props, b.props, "{kind}");
            assert_eq!(a.rails, b.rails, "{kind}");
            let c = Track::generate(kind, 4, 300.0);
            assert_ne!(a.props, c.props, "{kind}");
        }
    }

    #[test]
    fn curvature_is_the_bend_s_one_over_radius_with_its_sign() {
        for seed in 0..10 {
            for (kind, sign) in [(TrackKind::RightTurn, -1.0f32), (TrackKind::LeftTurn, 1.0)] {
                let t = Track::generate(kind, seed, 300.0);
                // The start is on the straight before the bend (45–75 m long).
                assert!(t.curvature_at(START_S).abs() < 1e-3, "{kind} {seed}");
                let k: Vec<f32> = (0..t.length() as usize)
                    .map(|s| sign * t.curvature_at(s as f32))
                    .collect();
                // The bend's radius is 16–24 m: its curvature 1/24–1/16, the right sign.
                let peak = k.iter().copied().fold(f32::MIN, f32::max);
                assert!(
                    (1.0 / 25.0..=1.0 / 15.0).contains(&peak),
                    "{kind} {seed}: {peak}"
                );
                assert!(
                    k.iter().all(|&c| c > -1e-3),
                    "{kind} {seed}: bends the wrong way"
                );
                // Curvature over the length is the whole turn (a quarter turn, ±5 %).
                let turn: f32 = k.iter().sum();
                assert!(
                    (turn - std::f32::consts::FRAC_PI_2).abs() < 0.1,
                    "{kind} {seed}: {turn}"
                );
            }
        }
    }

    #[test]
    fn tracks_are_long_enough_and_turn_the_right_way() {
        for seed in 0..20 {
            for kind in TrackKind::ALL {
                let t = Track::generate(kind, seed, 300.0);
                assert!(t.length() >= START_S + 300.0 + 100.0, "{kind} {seed}");
                let turn = wrap_angle(*t.headings.last().unwrap() - t.headings[0]);
                match kind {
                    TrackKind::Straight => assert_eq!(turn, 0.0),
                    TrackKind::RightTurn => assert!((turn + 1.57).abs() < 0.1, "{turn}"),
                    TrackKind::LeftTurn => assert!((turn - 1.57).abs() < 0.1, "{turn}"),
                    TrackKind::Curvy => assert!(turn.abs() < 1.8),
                    TrackKind::SBend => assert!(turn.abs() < 0.71, "{seed}: {turn}"),
                    TrackKind::Hairpin => {
                        assert!((2.6..=3.15).contains(&turn.abs()), "{seed}: {turn}")
                    }
                    TrackKind::Random | TrackKind::Town => {
                        assert!(turn.abs() <= 2.63, "{kind} {seed}: {turn}")
                    }
                }
            }
        }
    }

    /// Signed curvature (1/m, positive left) of each centre-line segment.
    fn curvatures(t: &Track) -> Vec<f32> {
        (1..t.points.len())
            .map(|i| wrap_angle(t.headings[i] - t.headings[i - 1]) / (t.s[i] - t.s[i - 1]))
            .collect()
    }

    /// Total turn of each bend (a run of same-signed curvature), radians.
    fn bends(t: &Track) -> Vec<f32> {
        let mut out: Vec<f32> = Vec::new();
        // The curvature of the segment before (0: a straight, which ends a bend).
        let mut last = 0.0f32;
        for (i, k) in curvatures(t).into_iter().enumerate() {
            let dh = wrap_angle(t.headings[i + 1] - t.headings[i]);
            match out.last_mut() {
                Some(bend) if k != 0.0 && last != 0.0 && k.signum() == last.signum() => *bend += dh,
                _ if k != 0.0 => out.push(dh),
                _ => {}
            }
            last = k;
        }
        out
    }

    #[test]
    fn new_families_have_their_shapes() {
        for seed in 0..40 {
            // An S-bend: two bends of 60–100°, one each way.
            let t = Track::generate(TrackKind::SBend, seed, 300.0);
            let b = bends(&t);
            assert_eq!(b.len(), 2, "s-bend {seed}: {b:?}");
            assert!(b[0].signum() != b[1].signum(), "s-bend {seed}: {b:?}");
            assert!(b.iter().all(|a| (1.04..=1.75).contains(&a.abs())), "{b:?}");
            // A hairpin: one bend of 150–180°, radius 14–18 m, its outer edge railed.
            let t = Track::generate(TrackKind::Hairpin, seed, 300.0);
            let b = bends(&t);
            assert_eq!(b.len(), 1, "hairpin {seed}: {b:?}");
            assert!((2.61..=3.15).contains(&b[0].abs()), "hairpin {seed}: {b:?}");
            let k = curvatures(&t).iter().fold(0.0f32, |m, k| m.max(k.abs()));
            assert!(
                (1.0 / 18.1..=1.0 / 13.9).contains(&k),
                "hairpin {seed}: radius {}",
                1.0 / k
            );
            let outer = if b[0] > 0.0 { Side::Right } else { Side::Left };
            let railed: Vec<&Rail> = t.rails.iter().filter(|r| r.d_inner < 4.0).collect();
            assert_eq!(railed.len(), 1, "hairpin {seed}");
            assert_eq!(railed[0].side, outer, "hairpin {seed}");
            // Random roads and towns: bends both ways; random radii 12–60 m, town corners 90°.
            for kind in [TrackKind::Random, TrackKind::Town] {
                let t = Track::generate(kind, seed, 300.0);
                let b = bends(&t);
                assert!(
                    b.iter().any(|a| *a > 0.0) && b.iter().any(|a| *a < 0.0),
                    "{kind} {seed}: {b:?}"
                );
                for k in curvatures(&t) {
                    assert!(
                        k.abs() <= 1.0 / 11.9,
                        "{kind} {seed}: radius {}",
                        1.0 / k.abs()
                    );
                }
                if kind == TrackKind::Town {
                    // Each corner 90° (± 5 %): straights of 25 m or more keep them apart.
                    assert!(
                        b.iter().all(|a| (1.49..=1.65).contains(&a.abs())),
                        "{seed}: {b:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn no_road_folds_onto_itself() {
        for kind in TrackKind::ALL {
            for seed in 0..60 {
                let t = Track::generate(kind, seed, 300.0);
                let c = closest_approach(&t.points);
                assert!(c >= FOLD_CLEARANCE, "{kind} {seed}: parts {c} m apart");
            }
        }
    }

    #[test]
    fn random_roads_have_guard_rails_on_random_stretches_of_either_edge() {
        let (mut left, mut right, mut railed, mut total) = (0, 0, 0.0, 0.0);
        for seed in 0..30 {
            let t = Track::generate(TrackKind::Random, seed, 300.0);
            for r in t.rails.iter().filter(|r| r.d_inner < 4.0) {
                assert_eq!(r.d_inner, ROAD_HALF_WIDTH + 0.05);
                match r.side {
                    Side::Left => left += 1,
                    Side::Right => right += 1,
                }
                railed += r.s1 - r.s0;
            }
            total += 2.0 * t.length();
        }
        assert!(left > 20 && right > 20, "{left} left, {right} right");
        let share = railed / total;
        assert!((0.2..=0.6).contains(&share), "{share} of both edges railed");
    }

    #[test]
    fn the_original_families_tracks_are_unchanged() {
        // The new families must not move the old ones' tracks (their seeds stay comparable):
        // a digest of seed 3's centre line and scenery, per original family.
        let digest = |t: &Track| {
            let mut h = 0u64;
            let mut eat = |x: f32| h = (h ^ x.to_bits() as u64).wrapping_mul(0x100_0000_01B3);
            for p in &t.points {
                eat(p.x);
                eat(p.y);
            }
            for r in &t.rails {
                eat(r.s0);
                eat(r.s1);
            }
            for p in &t.props {
                eat(p.pos.x);
                eat(p.pos.y);
            }
            h
        };
        let got: Vec<u64> = TrackKind::ORIGINAL
            .iter()
            .map(|&k| digest(&Track::generate(k, 3, 300.0)))
            .collect();
        assert_eq!(got, ORIGINAL_DIGESTS);
    }

    #[test]
    fn projection_recovers_road_coordinates() {
        let t = Track::generate(TrackKind::Curvy, 11, 300.0);
        let mut hint = None;
        for i in 0..200 {
            let s = 5.0 + i as f32 * 1.7;
            let d = ((i % 9) as f32 - 4.0) * 1.5;
            let p = t.world(s, d);
            let pr = t.project(p, hint);
            // Normals jump by the segment angle at each sample, so `s` is recovered to within
            // |d|·Δθ/2 (6 m · 0.02 rad / 2 on the tightest bend).
            assert!((pr.s - s).abs() < 0.1, "s {s} -> {}", pr.s);
            assert!((pr.d - d).abs() < 0.02, "d {d} -> {}", pr.d);
            hint = Some(pr.index);
        }
    }

    #[test]
    fn coarse_clearance_agrees_with_full_projection() {
        let t = Track::generate(TrackKind::RightTurn, 8, 300.0);
        let mut rng = Rng::new(1);
        for _ in 0..3000 {
            let p = Point2::new(
                rng.range(-50.0, 150.0) as f32,
                rng.range(-150.0, 50.0) as f32,
            );
            let clear = rng.range(0.5, 15.0) as f32;
            assert_eq!(
                t.is_clear(p, clear),
                t.distance_to_centre(p) >= clear,
                "{p} {clear}"
            );
        }
    }

    #[test]
    fn props_keep_off_the_road_and_sidewalk() {
        for kind in TrackKind::ALL {
            let t = Track::generate(kind, 5, 300.0);
            assert!(t.props.len() > 30, "{kind}: {}", t.props.len());
            for p in &t.props {
                let d = t.distance_to_centre(p.pos);
                assert!(d > ROAD_HALF_WIDTH, "{p:?} at {d}");
            }
        }
    }
}
