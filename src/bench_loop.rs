//! `latentdrive bench loop`: the whole loop as `train` runs it (replay service, learner and
//! actor processes over a router), measured between two moments after a warm-up: environment
//! steps/s, updates/s, the samples per insert the rate limiter actually held, and where each
//! role's loop spent its time (from the roles' own counters in their statuses).

use crate::cli::LoopBenchArgs;
use crate::train::{TrainOptions, train};
use anyhow::{Context, Result};
use latentdrive_common::config::{Config, NetMode};
use latentdrive_common::keys::Keys;
use latentdrive_common::net;
use latentdrive_common::status::{ActorStatus, LearnerStatus, ReplayStatus, RoleStatus};
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// What the bench prints.
#[derive(Clone, Debug, Serialize)]
pub struct LoopReport {
    pub actors: usize,
    pub envs_per_actor: usize,
    pub measured_steps: u64,
    pub seconds: f64,
    pub env_steps_per_sec: f64,
    pub updates_per_sec: f64,
    /// Sampled transitions per inserted one over the measurement (512: one update of 512 per
    /// environment step, the paper's pace).
    pub samples_per_insert: f64,
    /// Fractions of the actors' loop time (all actors together).
    pub actor: BTreeMap<String, f64>,
    /// Fractions of the learner's loop time.
    pub learner: BTreeMap<String, f64>,
}

/// The run's statuses at one moment.
#[derive(Clone)]
struct Moment {
    at: Instant,
    replay: ReplayStatus,
    learner: LearnerStatus,
    actors: Vec<ActorStatus>,
}

type Seen = Arc<Mutex<BTreeMap<String, RoleStatus>>>;

fn moment(seen: &Seen, actors: usize) -> Option<Moment> {
    let s = seen.lock().ok()?;
    let (mut replay, mut learner, mut list) = (None, None, Vec::new());
    for status in s.values() {
        match status {
            RoleStatus::Replay(r) => replay = Some(r.clone()),
            RoleStatus::Learner(l) => learner = Some(l.clone()),
            RoleStatus::Actor(a) => list.push(a.clone()),
        }
    }
    (list.len() == actors).then_some(())?;
    Some(Moment {
        at: Instant::now(),
        replay: replay?,
        learner: learner?,
        actors: list,
    })
}

/// Waits (at most `limit`) until the replay service has accepted `steps` transitions.
fn wait_for_steps(seen: &Seen, actors: usize, steps: u64, limit: Duration) -> Result<Moment> {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(m) = moment(seen, actors).filter(|m| m.replay.env_steps >= steps) {
            return Ok(m);
        }
        anyhow::ensure!(
            Instant::now() < deadline,
            "the loop did not reach {steps} environment steps within {} s",
            limit.as_secs()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Fractions of `total` for each named counter.
fn fractions(parts: &[(&str, f64)], total: f64) -> BTreeMap<String, f64> {
    parts
        .iter()
        .map(|(name, ms)| (name.to_string(), ms / total.max(1e-9)))
        .collect()
}

fn report(args: &LoopBenchArgs, envs: usize, a: &Moment, b: &Moment) -> LoopReport {
    let dt = (b.at - a.at).as_secs_f64();
    let steps = b.replay.env_steps - a.replay.env_steps;
    let (inserts, samples) = (
        b.replay.table.inserts - a.replay.table.inserts,
        b.replay.table.samples - a.replay.table.samples,
    );
    let sum = |m: &Moment, f: &dyn Fn(&ActorStatus) -> f64| m.actors.iter().map(f).sum::<f64>();
    let d = |f: &dyn Fn(&ActorStatus) -> f64| sum(b, f) - sum(a, f);
    let actor_total = d(&|s| s.time.total_ms);
    let actor = fractions(
        &[
            ("render", d(&|s| s.time.render_ms)),
            ("encode", d(&|s| s.time.encode_ms)),
            ("render_and_encode", d(&|s| s.time.overlap_ms)),
            ("act", d(&|s| s.time.act_ms)),
            ("publish", d(&|s| s.time.publish_ms)),
            ("paused_for_replay", d(&|s| s.time.paused_ms)),
        ],
        actor_total,
    );
    let (la, lb) = (&a.learner.time, &b.learner.time);
    let learner = fractions(
        &[
            ("sample", lb.sample_ms - la.sample_ms),
            ("update", lb.update_ms - la.update_ms),
            ("weights", lb.weights_ms - la.weights_ms),
            ("checkpoint", lb.checkpoint_ms - la.checkpoint_ms),
        ],
        lb.total_ms - la.total_ms,
    );
    LoopReport {
        actors: args.actors,
        envs_per_actor: envs,
        measured_steps: steps,
        seconds: dt,
        env_steps_per_sec: steps as f64 / dt,
        updates_per_sec: (b.learner.updates - a.learner.updates) as f64 / dt,
        samples_per_insert: samples as f64 / inserts.max(1) as f64,
        actor,
        learner,
    }
}

/// Runs the bench: `train` with the configuration (the paper's setting by default) for the
/// warm-up and the measured steps, watched through a router of its own.
pub fn run(config: &Config, args: LoopBenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.actors >= 1 && args.steps >= 1,
        "--actors and --steps must be at least 1"
    );
    let port = net::free_loopback_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut cfg = config.clone();
    cfg.run.name = format!("bench-loop-{}", std::process::id());
    let dir = std::env::temp_dir().join(&cfg.run.name);
    let _ = std::fs::remove_dir_all(&dir);
    cfg.run.dir = dir.display().to_string();
    cfg.run.actors = args.actors;
    cfg.run.max_steps = args.warmup + args.steps + 2000;
    let mut router = cfg.net.clone();
    (router.mode, router.listen, router.connect) =
        (NetMode::Router, vec![endpoint.clone()], vec![]);
    let session = net::open(&router)?;
    (cfg.net.mode, cfg.net.connect, cfg.net.listen) = (NetMode::Client, vec![endpoint], vec![]);
    cfg.validate()?;
    let keys = Keys::new(&cfg.run.name).context("run name")?;
    let seen: Seen = Arc::default();
    let into = seen.clone();
    let _statuses = session
        .declare_subscriber(keys.status_all())
        .callback(move |s| {
            if let (Ok(status), Ok(mut m)) =
                (RoleStatus::parse(&s.payload().to_bytes()), into.lock())
            {
                m.insert(s.key_expr().as_str().to_string(), status);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let stop = Arc::new(AtomicBool::new(false));
    let opts = TrainOptions {
        quiet: true,
        ..TrainOptions::default()
    };
    let (run_cfg, run_stop) = (cfg.clone(), stop.clone());
    let trainer = std::thread::spawn(move || train(run_cfg, opts, run_stop));
    let limit = Duration::from_secs(600);
    let outcome = wait_for_steps(&seen, args.actors, args.warmup, limit).and_then(|a| {
        let b = wait_for_steps(&seen, args.actors, args.warmup + args.steps, limit)?;
        Ok(report(&args, cfg.actor.envs, &a, &b))
    });
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let trained = trainer
        .join()
        .map_err(|_| anyhow::anyhow!("the training thread panicked"))?;
    let _ = std::fs::remove_dir_all(&dir);
    let report = outcome?;
    trained?;
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}
