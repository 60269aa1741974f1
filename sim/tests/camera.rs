//! The camera's contracts: labels where the geometry puts them, weather that changes RGB and
//! never a label, every class visible somewhere, bit-for-bit determinism. These need a graphics
//! adapter (on a machine without a GPU: Mesa's software Vulkan, which CI installs).

use latentdrive_common::Class;
use latentdrive_common::config::{SimConfig, TrackKind, Weather};
use latentdrive_sim::episode::OWN_LANE_D;
use latentdrive_sim::render::view_projection;
use latentdrive_sim::tools::pursuit_action;
use latentdrive_sim::track::{ROAD_HALF_WIDTH, START_S};
use latentdrive_sim::{Gpu, IMAGE_SIZE, Scenario, VecEnv};
use nalgebra::Vector4;
use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::sync::{Arc, OnceLock};

fn gpu() -> Arc<Gpu> {
    static GPU: OnceLock<Arc<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| Gpu::new().expect("a graphics adapter (install mesa-vulkan-drivers)"))
        .clone()
}

fn scenario(track: TrackKind, weather: Weather, seed: u64) -> Scenario {
    Scenario {
        track,
        weather,
        seed,
    }
}

const N: usize = IMAGE_SIZE as usize;

/// The pixel (column, row) where the ground point `(s, d)` appears in env 0's camera.
fn pixel_of(env: &VecEnv, s: f32, d: f32, z: f32) -> Option<(usize, usize)> {
    let e = env.episode(0);
    let p = e.track.world(s, d);
    let clip = view_projection(&e.camera()) * Vector4::new(p.x, p.y, z, 1.0);
    if clip.w <= 0.0 {
        return None;
    }
    let (x, y) = (clip.x / clip.w, clip.y / clip.w);
    if x.abs() >= 1.0 || y.abs() >= 1.0 {
        return None;
    }
    let col = ((x + 1.0) / 2.0 * N as f32) as usize;
    let row = ((1.0 - y) / 2.0 * N as f32) as usize;
    Some((col.min(N - 1), row.min(N - 1)))
}

fn label_near(labels: &[u8], (col, row): (usize, usize), class: Class) -> bool {
    let r0 = row.saturating_sub(1);
    let c0 = col.saturating_sub(1);
    (r0..(row + 2).min(N)).any(|r| (c0..(col + 2).min(N)).any(|c| labels[r * N + c] == class.id()))
}

#[test]
fn straight_ahead_at_the_bottom_is_road() {
    for track in TrackKind::ALL {
        for seed in 0..3 {
            let env = VecEnv::new(
                SimConfig::default(),
                &[scenario(track, Weather::Clear, seed)],
                Some(gpu()),
            )
            .unwrap();
            let labels = env.labels(0);
            // The bottom 8 rows, middle 16 columns.
            for row in N - 8..N {
                for col in N / 2 - 8..N / 2 + 8 {
                    let id = labels[row * N + col];
                    assert!(
                        id == Class::Road.id() || id == Class::RoadLine.id(),
                        "{track} seed {seed}: pixel ({col},{row}) is {id}"
                    );
                }
            }
        }
    }
}

#[test]
fn lines_and_sidewalks_appear_where_the_geometry_puts_them() {
    let env = VecEnv::new(
        SimConfig::default(),
        &[scenario(TrackKind::Straight, Weather::Clear, 4)],
        Some(gpu()),
    )
    .unwrap();
    let labels = env.labels(0);
    let cam_s = START_S + 1.2;
    let mut checked = 0;
    for ahead in [4.0f32, 5.0, 6.0, 8.0] {
        let s = cam_s + ahead;
        // The solid right edge line sits at |d| ∈ [3.2, 3.35].
        if let Some(px) = pixel_of(&env, s, -3.275, 0.0) {
            assert!(
                label_near(labels, px, Class::RoadLine),
                "edge line at {ahead} m: {px:?}"
            );
            checked += 1;
        }
        // The middle of the right sidewalk (raised by the kerb).
        if let Some(px) = pixel_of(&env, s, -(ROAD_HALF_WIDTH + 1.25), 0.15) {
            assert_eq!(
                labels[px.1 * N + px.0],
                Class::Sidewalk.id(),
                "sidewalk at {ahead} m"
            );
            checked += 1;
        }
        // The middle of the own lane, and of the opposing lane.
        for d in [OWN_LANE_D, -OWN_LANE_D] {
            if let Some(px) = pixel_of(&env, s, d, 0.0) {
                assert_eq!(
                    labels[px.1 * N + px.0],
                    Class::Road.id(),
                    "lane at {ahead} m, d {d}"
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 12, "only {checked} points were in view");
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as i32 - *y as i32).abs() as f64)
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn weather_changes_rgb_and_never_a_label() {
    let cfg = SimConfig::default();
    for track in [
        TrackKind::RightTurn,
        TrackKind::LeftTurn,
        TrackKind::Hairpin,
        TrackKind::Random,
    ] {
        let scenarios: Vec<Scenario> = Weather::ALL
            .iter()
            .map(|&w| scenario(track, w, 7))
            .collect();
        let mut env = VecEnv::new(cfg.clone(), &scenarios, Some(gpu())).unwrap();
        for step in 0..30 {
            if step % 10 == 0 {
                for (i, w) in Weather::ALL.iter().enumerate().skip(1) {
                    assert_eq!(
                        env.labels(i),
                        env.labels(0),
                        "{track} {w} step {step}: labels differ"
                    );
                    // Presets differ by at least 0.1 in light or fog colour: several grey levels
                    // on average. Rendering is deterministic, so an ignored preset gives 0.
                    let mad = mean_abs_diff(env.rgb(i), env.rgb(0));
                    assert!(
                        mad > 6.0,
                        "{track} {w} step {step}: RGB barely changes ({mad:.2})"
                    );
                }
            }
            env.step(&vec![1; scenarios.len()]).unwrap();
        }
    }
}

#[test]
fn every_class_appears_in_some_image() {
    let cfg = SimConfig::default();
    let scenarios: Vec<Scenario> = TrackKind::ALL
        .iter()
        .map(|&t| scenario(t, Weather::Clear, 1))
        .collect();
    let mut env = VecEnv::new(cfg.clone(), &scenarios, Some(gpu())).unwrap();
    let mut seen = [0u64; 13];
    for _ in 0..120 {
        for i in 0..env.len() {
            for &id in env.labels(i) {
                seen[id as usize] += 1;
            }
        }
        let actions: Vec<usize> = (0..env.len())
            .map(|i| pursuit_action(env.episode(i), &cfg, 5.0))
            .collect();
        let done: Vec<usize> = (0..env.len()).filter(|&i| env.infos()[i].done()).collect();
        if !done.is_empty() {
            let resets: Vec<_> = done
                .iter()
                .map(|&i| {
                    (
                        i,
                        scenario(scenarios[i].track, Weather::Clear, 50 + i as u64),
                    )
                })
                .collect();
            env.reset(&resets).unwrap();
        }
        env.step(&actions).unwrap();
    }
    for class in Class::ALL {
        assert!(
            seen[class.id() as usize] > 0,
            "{class:?} never appeared: {seen:?}"
        );
    }
    // Nothing outside the 13 ids is ever written.
    assert!(env.labels(0).iter().all(|&id| (id as usize) < 13));
}

fn run_hash(seed: u64) -> u64 {
    let cfg = SimConfig::default();
    let scenarios = [
        scenario(TrackKind::Curvy, Weather::Fog, seed),
        scenario(TrackKind::RightTurn, Weather::Sunset, seed + 1),
        scenario(TrackKind::Hairpin, Weather::Night, seed + 2),
        scenario(TrackKind::Random, Weather::HeavyRain, seed + 3),
    ];
    let mut env = VecEnv::new(cfg.clone(), &scenarios, Some(gpu())).unwrap();
    let mut h = DefaultHasher::new();
    let mut next = 100;
    for t in 0..200usize {
        let resets: Vec<_> = (0..env.len())
            .filter(|&i| env.infos()[i].done())
            .map(|i| {
                next += 1;
                (
                    i,
                    Scenario {
                        seed: next,
                        ..scenarios[i]
                    },
                )
            })
            .collect();
        if !resets.is_empty() {
            env.reset(&resets).unwrap();
        }
        let actions: Vec<usize> = (0..env.len()).map(|i| (t / 6 + i) % 3).collect();
        env.step(&actions).unwrap();
        for i in 0..env.len() {
            let info = env.infos()[i];
            info.pose.x.to_bits().hash(&mut h);
            info.pose.y.to_bits().hash(&mut h);
            info.pose.yaw.to_bits().hash(&mut h);
            info.reward.to_bits().hash(&mut h);
            env.rgb(i).hash(&mut h);
            env.labels(i).hash(&mut h);
        }
    }
    h.finish()
}

#[test]
fn two_hundred_seeded_steps_hash_the_same_twice() {
    let a = run_hash(5);
    let b = run_hash(5);
    assert_eq!(a, b);
    assert_ne!(a, run_hash(6), "a different seed must give a different run");
}

#[test]
fn vectorised_frames_equal_single_env_frames() {
    let cfg = SimConfig::default();
    let scenarios = [
        scenario(TrackKind::Straight, Weather::Clear, 2),
        scenario(TrackKind::LeftTurn, Weather::Wet, 3),
        scenario(TrackKind::Curvy, Weather::Overcast, 4),
    ];
    let mut vec = VecEnv::new(cfg.clone(), &scenarios, Some(gpu())).unwrap();
    let mut singles: Vec<VecEnv> = scenarios
        .iter()
        .map(|s| VecEnv::new(cfg.clone(), &[*s], Some(gpu())).unwrap())
        .collect();
    for _ in 0..5 {
        vec.step(&[1, 1, 1]).unwrap();
        for s in singles.iter_mut() {
            s.step(&[1]).unwrap();
        }
    }
    for (i, s) in singles.iter().enumerate() {
        assert_eq!(vec.rgb(i), s.rgb(0), "env {i} rgb");
        assert_eq!(vec.labels(i), s.labels(0), "env {i} labels");
        assert_eq!(vec.infos()[i], s.infos()[0]);
    }
}

#[test]
fn stepping_rejects_bad_input_without_panicking() {
    let cfg = SimConfig::default();
    let mut env = VecEnv::new(
        cfg,
        &[scenario(TrackKind::Straight, Weather::Clear, 0)],
        Some(gpu()),
    )
    .unwrap();
    assert!(env.step(&[3]).is_err(), "action out of range");
    assert!(env.step(&[0, 1]).is_err(), "wrong number of actions");
    assert!(
        env.reset(&[(5, scenario(TrackKind::Straight, Weather::Clear, 0))])
            .is_err()
    );
    assert!(env.step(&[1]).is_ok());
}

fn mean_luma(rgb: &[u8], rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) -> f64 {
    let side = IMAGE_SIZE as usize;
    let (mut sum, mut n) = (0.0, 0usize);
    for r in rows {
        for c in cols.clone() {
            let p = &rgb[(r * side + c) * 3..(r * side + c) * 3 + 3];
            sum += 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64;
            n += 1;
        }
    }
    sum / n as f64
}

#[test]
fn night_is_dark_but_for_the_headlights_and_rain_streaks_the_image() {
    let cfg = SimConfig::default();
    let weathers = [Weather::Clear, Weather::Night, Weather::HeavyRain];
    let scenarios: Vec<Scenario> = weathers
        .iter()
        .map(|&w| scenario(TrackKind::Straight, w, 3))
        .collect();
    let env = VecEnv::new(cfg, &scenarios, Some(gpu())).unwrap();
    let (clear, night, rain) = (env.rgb(0), env.rgb(1), env.rgb(2));
    let whole = |img| mean_luma(img, 0..128, 0..128);
    assert!(
        whole(night) < 0.35 * whole(clear),
        "night {:.1} against clear {:.1}",
        whole(night),
        whole(clear)
    );
    // The road just ahead (bottom centre) is lit; the sky above the horizon is not.
    let ahead = mean_luma(night, 84..120, 44..84);
    let sky = mean_luma(night, 0..12, 0..128);
    assert!(ahead > 2.0 * sky, "road ahead {ahead:.1}, sky {sky:.1}");
    // Rain: streaks one pixel wide, so pixels brighter than both their left and right
    // neighbours; clear air has next to none.
    let peaks = |img: &[u8]| {
        let side = IMAGE_SIZE as usize;
        let luma = |r: usize, c: usize| mean_luma(img, r..r + 1, c..c + 1);
        let mut n = 0;
        for r in 0..side {
            for c in 1..side - 1 {
                let p = luma(r, c);
                n += usize::from(p > luma(r, c - 1) + 12.0 && p > luma(r, c + 1) + 12.0);
            }
        }
        n as f64 / (side * (side - 2)) as f64
    };
    assert!(
        peaks(rain) > 0.03 && peaks(rain) > 5.0 * peaks(clear),
        "streak pixels: rain {:.4}, clear {:.4}",
        peaks(rain),
        peaks(clear)
    );
}
