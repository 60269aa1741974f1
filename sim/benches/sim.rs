//! Costs of the simulator's parts, one line each: `cargo bench -p latentdrive-sim`.
//! (The end-to-end figure is `latentdrive sim bench`.)

use latentdrive_common::config::{SimConfig, TrackKind, Weather};
use latentdrive_sim::episode::max_drive;
use latentdrive_sim::mesh::Mesh;
use latentdrive_sim::track::Track;
use latentdrive_sim::{Episode, Gpu, Scenario, VecEnv};
use std::time::Instant;

/// `cargo bench` passes `--bench`; under `cargo test` the bench runs once per item, as a smoke
/// test.
fn scale(n: usize) -> usize {
    if std::env::args().any(|a| a == "--bench") {
        n
    } else {
        1
    }
}

fn time<R>(what: &str, n: usize, mut f: impl FnMut(usize) -> R) {
    let n = scale(n);
    let start = Instant::now();
    for i in 0..n {
        std::hint::black_box(f(i));
    }
    let per = start.elapsed().as_secs_f64() / n as f64;
    println!("{what:<44} {:>10.1} µs  ({:.0}/s)", per * 1e6, 1.0 / per);
}

fn main() {
    let cfg = SimConfig::default();
    let drive = max_drive(&cfg);
    for kind in TrackKind::ALL {
        time(&format!("track generate {kind}"), 20, |i| {
            Track::generate(kind, i as u64, drive)
        });
    }
    let track = Track::generate(TrackKind::Curvy, 1, drive);
    time("mesh build (curvy)", 50, |_| Mesh::build(&track));
    let scenario = Scenario {
        track: TrackKind::Curvy,
        weather: Weather::Clear,
        seed: 1,
    };
    time("episode reset (track + rapier world)", 20, |_| {
        Episode::new(&cfg, scenario)
    });
    let mut e = Episode::new(&cfg, scenario);
    time("episode step (physics + l, r)", 400, |_| e.step(&cfg, 1));
    let gpu = match Gpu::new() {
        Ok(g) => g,
        Err(e) => {
            println!("no adapter, rendering skipped: {e}");
            return;
        }
    };
    for n in [1usize, 4, 16] {
        let scenarios: Vec<Scenario> = (0..n as u64)
            .map(|s| Scenario {
                track: TrackKind::RightTurn,
                weather: Weather::Clear,
                seed: s,
            })
            .collect();
        let mut env = VecEnv::new(cfg.clone(), &scenarios, Some(gpu.clone())).unwrap();
        let actions = vec![1usize; n];
        let mut k = 0u64;
        time(
            &format!("vec step + render, {n} envs (per vector step)"),
            1600 / n,
            |_| {
                k += 1;
                let resets: Vec<_> = (0..n)
                    .filter(|&i| env.infos()[i].done())
                    .map(|i| {
                        (
                            i,
                            Scenario {
                                seed: 100 + k,
                                ..scenarios[i]
                            },
                        )
                    })
                    .collect();
                if !resets.is_empty() {
                    env.reset(&resets).unwrap();
                }
                env.step(&actions).unwrap();
            },
        );
        println!("  triangles per view: {}", env.last_triangles() / n as u64);
    }
}
