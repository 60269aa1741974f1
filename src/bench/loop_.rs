//! `latentdrive bench loop`: the whole loop as `train` runs it (replay service, learner and
//! actor processes over a router), measured between two moments after a warm-up: environment
//! steps/s, updates/s, the samples per insert the rate limiter actually held, where each
//! role's loop spent its time (from the roles' own counters in their statuses) and each
//! process's CPU. Before it, the parts alone on the same machine: the learner's updates/s
//! (its update on random batches, nothing else running) and the actors' env steps/s (with a
//! replay service that takes everything and no learner), so that the report says what share of
//! what its parts allow the loop reaches: `min(actors alone, learner alone × batch /
//! samples per insert)`.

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
    /// Cores (CPU time over wall time) of each process during the measurement: `replay`,
    /// `learner`, `actor-0`…, and `supervisor` (this process: `train`'s supervisor, the router
    /// and the bench's own watching).
    pub cores: BTreeMap<String, f64>,
    /// The parts alone, measured just before the loop.
    pub parts: Parts,
}

/// What the loop's parts do alone on this machine, and the loop against them.
#[derive(Clone, Debug, Serialize)]
pub struct Parts {
    /// The learner's update alone (`bench learner`'s measurement, this configuration's network
    /// and batch, `learner.threads` threads).
    pub learner_updates_per_sec: f64,
    /// The actors with a replay service that takes everything and no learner.
    pub actors_env_steps_per_sec: f64,
    /// Cores of each process in that measurement (`replay`, `actor-0`, …).
    pub actors_alone_cores: BTreeMap<String, f64>,
    /// The samples per insert the learner must serve at the least: `samples_per_insert`, or
    /// the flat-out mode's lower bound.
    pub samples_per_insert: f64,
    /// `min(actors, learner × batch / samples_per_insert)`: the loop's pace if nothing were
    /// lost between its parts.
    pub bound_env_steps_per_sec: f64,
    /// Which part sets the bound: `actors` or `learner`.
    pub bound_by: String,
    /// The loop's env steps/s over the bound.
    pub share: f64,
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
        cores: BTreeMap::new(),
        parts: Parts {
            learner_updates_per_sec: 0.0,
            actors_env_steps_per_sec: 0.0,
            actors_alone_cores: BTreeMap::new(),
            samples_per_insert: 0.0,
            bound_env_steps_per_sec: 0.0,
            bound_by: String::new(),
            share: 0.0,
        },
    }
}

/// CPU seconds of this process and of each child role process (named by its role and id from
/// its command line).
fn cpu_by_process() -> BTreeMap<String, f64> {
    let me = std::process::id();
    let mut out = BTreeMap::new();
    if let Some((cpu, _)) = crate::bench::scale::usage(me) {
        out.insert("supervisor".to_string(), cpu);
    }
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for entry in dir.flatten() {
        let Some(pid) = entry
            .file_name()
            .to_str()
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        if ppid != Some(me) {
            continue;
        }
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let role = args
            .iter()
            .position(|a| ["replay", "learner", "actor"].contains(&a.as_str()));
        let id = args
            .iter()
            .position(|a| a == "--id")
            .and_then(|i| args.get(i + 1));
        if let (Some(r), Some((cpu, _))) = (role, crate::bench::scale::usage(pid)) {
            let name = match (args[r].as_str(), id) {
                ("actor", Some(id)) => format!("actor-{id}"),
                (role, _) => role.to_string(),
            };
            *out.entry(name).or_insert(0.0) += cpu;
        }
    }
    out
}

/// Cores used between two readings of [`cpu_by_process`] `seconds` apart.
fn cores(
    a: &BTreeMap<String, f64>,
    b: &BTreeMap<String, f64>,
    seconds: f64,
) -> BTreeMap<String, f64> {
    b.iter()
        .filter_map(|(k, v1)| a.get(k).map(|v0| (k.clone(), (v1 - v0) / seconds)))
        .collect()
}

/// Runs the bench: the parts alone (the learner's update, then the actors without a learner),
/// then `train` with the configuration (the paper's setting by default) for the warm-up and the
/// measured steps, each watched through a router of its own.
pub fn run(config: &Config, args: LoopBenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.actors >= 1 && args.steps >= 1,
        "--actors and --steps must be at least 1"
    );
    let dqn = latentdrive_learner::dqn::DqnConfig::from_config(config);
    let learner_alone =
        latentdrive_learner::dqn::bench_updates(&dqn, config.learner.batch_size, 5.0);
    let (actors_alone, actors_alone_cores) = actors_alone(config, &args)?;
    let mut report = the_loop(config, &args)?;
    let spi = match config.replay.flat_out() {
        Some((min, _)) => min,
        None => config.replay.samples_per_insert,
    };
    let learner_pace = if spi > 0.0 {
        learner_alone * config.learner.batch_size as f64 / spi
    } else {
        f64::INFINITY
    };
    let (bound, by) = if learner_pace < actors_alone {
        (learner_pace, "learner")
    } else {
        (actors_alone, "actors")
    };
    report.parts = Parts {
        learner_updates_per_sec: learner_alone,
        actors_env_steps_per_sec: actors_alone,
        actors_alone_cores,
        samples_per_insert: spi,
        bound_env_steps_per_sec: bound,
        bound_by: by.into(),
        share: report.env_steps_per_sec / bound,
    };
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}

/// A configuration of its own for one of the bench's runs: a run name and folder of its own,
/// a client of a router the bench opens on loopback (returned).
fn own_run(config: &Config, what: &str, args: &LoopBenchArgs) -> Result<(Config, zenoh::Session)> {
    let port = net::free_loopback_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut cfg = config.clone();
    cfg.run.name = format!("bench-{what}-{}", std::process::id());
    let dir = std::env::temp_dir().join(&cfg.run.name);
    let _ = std::fs::remove_dir_all(&dir);
    cfg.run.dir = dir.display().to_string();
    cfg.run.actors = args.actors;
    cfg.run.max_steps = args.warmup + args.steps + 2000;
    let mut router = cfg.net.clone();
    (router.mode, router.listen, router.connect) =
        (NetMode::Router, vec![endpoint.clone()], vec![]);
    let session = net::open(&router)?;
    // As `train` runs its roles around its own router.
    cfg.net = crate::train::local_roles(&cfg.net, &endpoint);
    cfg.validate()?;
    Ok((cfg, session))
}

/// Every status of the run, by key.
fn watch(session: &zenoh::Session, cfg: &Config) -> Result<(Seen, zenoh::pubsub::Subscriber<()>)> {
    let keys = Keys::new(&cfg.run.name).context("run name")?;
    let seen: Seen = Arc::default();
    let into = seen.clone();
    let sub = session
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
    Ok((seen, sub))
}

/// The actors' env steps/s with nothing holding them back: a replay service that takes every
/// transition (rate limiter off) and no learner (they act on their first weights); and each
/// process's cores meanwhile.
fn actors_alone(config: &Config, args: &LoopBenchArgs) -> Result<(f64, BTreeMap<String, f64>)> {
    let (mut cfg, session) = own_run(config, "actors", args)?;
    cfg.replay.samples_per_insert = 0.0;
    cfg.replay.samples_per_insert_bounds.clear();
    cfg.replay.snapshot_every_s = 3600.0;
    let dir = std::path::PathBuf::from(&cfg.run.dir);
    std::fs::create_dir_all(&dir)?;
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml())?;
    let (seen, _sub) = watch(&session, &cfg)?;
    let exe = std::env::current_exe()?;
    let mut children = Vec::new();
    for (role, id) in std::iter::once(("replay", 0)).chain((0..args.actors).map(|i| ("actor", i))) {
        let log = std::fs::File::create(dir.join(format!("{role}-{id}.log")))?;
        let mut cmd = std::process::Command::new(&exe);
        cmd.arg("--config")
            .arg(&config_path)
            .args([role, "--id", &id.to_string()]);
        if role == "actor" {
            cmd.args(["--actors", &args.actors.to_string()]);
        }
        let child = cmd
            .stdin(std::process::Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting the {role}"))?;
        children.push(child);
    }
    let roles = crate::bench::scale::Roles(children);
    let steps = |seen: &Seen| -> Option<u64> {
        let s = seen.lock().ok()?;
        s.values().find_map(|r| match r {
            RoleStatus::Replay(r) => Some(r.env_steps),
            _ => None,
        })
    };
    let wait = |target: u64| -> Result<(Instant, u64)> {
        let deadline = Instant::now() + Duration::from_secs(600);
        loop {
            if let Some(n) = steps(&seen).filter(|&n| n >= target) {
                return Ok((Instant::now(), n));
            }
            anyhow::ensure!(
                Instant::now() < deadline,
                "the actors alone did not reach {target} environment steps within 600 s"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    let outcome = wait(args.warmup).and_then(|(t0, n0)| {
        let cpu_a = cpu_by_process();
        let (t1, n1) = wait(args.warmup + args.steps)?;
        let mut used = cores(&cpu_a, &cpu_by_process(), (t1 - t0).as_secs_f64());
        used.remove("supervisor");
        Ok(((n1 - n0) as f64 / (t1 - t0).as_secs_f64(), used))
    });
    drop(roles);
    let _ = std::fs::remove_dir_all(&dir);
    outcome
}

/// The loop as `train` runs it.
fn the_loop(config: &Config, args: &LoopBenchArgs) -> Result<LoopReport> {
    let (cfg, session) = own_run(config, "loop", args)?;
    let (seen, _sub) = watch(&session, &cfg)?;
    let stop = Arc::new(AtomicBool::new(false));
    let opts = TrainOptions {
        quiet: true,
        ..TrainOptions::default()
    };
    let (run_cfg, run_stop) = (cfg.clone(), stop.clone());
    let trainer = std::thread::spawn(move || train(run_cfg, opts, run_stop));
    let limit = Duration::from_secs(600);
    let outcome = wait_for_steps(&seen, args.actors, args.warmup, limit).and_then(|a| {
        let cpu_a = cpu_by_process();
        let b = wait_for_steps(&seen, args.actors, args.warmup + args.steps, limit)?;
        let cpu_b = cpu_by_process();
        let mut report = report(args, cfg.actor.envs, &a, &b);
        report.cores = cores(&cpu_a, &cpu_b, report.seconds);
        Ok(report)
    });
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let trained = trainer
        .join()
        .map_err(|_| anyhow::anyhow!("the training thread panicked"))?;
    let _ = std::fs::remove_dir_all(&cfg.run.dir);
    let report = outcome?;
    trained?;
    Ok(report)
}
