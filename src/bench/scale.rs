//! `latentdrive bench scale --actors N`: what one replay service and one learner serve. N light
//! actor sessions (synthetic transitions at a set rate, no rendering, each its own zenoh session
//! and sequence numbers, pausing when the replay service asks) publish through a router to a
//! replay service and a learner running as child processes; the bench reads their statuses and
//! their CPU time and memory from /proc, and times each weights broadcast's fan-out to the N
//! sessions. It says which role saturates first.

use crate::cli::ScaleBenchArgs;
use anyhow::{Context, Result};
use latentdrive_common::config::{Config, NetMode};
use latentdrive_common::keys::Keys;
use latentdrive_common::messages::{self, Flow};
use latentdrive_common::net;
use latentdrive_common::status::{LearnerStatus, ReplayStatus, RoleStatus};
use latentdrive_common::transition::Transition;
use latentdrive_common::{sequence, wire};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// What the bench prints.
#[derive(Clone, Debug, Serialize)]
pub struct ScaleReport {
    pub actors: usize,
    /// The configured ratio (the flat-out mode: its upper bound).
    pub samples_per_insert: f64,
    /// The flat-out mode's `[min, max]` (`replay.samples_per_insert_bounds`; empty: off).
    pub samples_per_insert_bounds: Vec<f64>,
    /// Samples per insert the replay table counted over the measurement.
    pub samples_per_insert_held: f64,
    /// Transitions each actor offered per second.
    pub offered_per_actor: f64,
    pub offered_transitions_per_sec: f64,
    pub accepted_transitions_per_sec: f64,
    /// Messages missing at the replay service (by sequence number), all actors.
    pub gaps: u64,
    pub rejected: u64,
    /// Share of the time the actors were told to wait by the rate limiter.
    pub paused_fraction: f64,
    pub updates_per_sec: f64,
    /// The learner's mean wait for a batch.
    pub sample_wait_ms: f64,
    /// From the first to the last of the N sessions receiving one weights broadcast.
    pub weights_fanout_ms_p50: f64,
    pub weights_fanout_ms_max: f64,
    /// Cores used (CPU time over wall time) and resident memory.
    pub replay_cores: f64,
    pub replay_rss_mb: f64,
    pub learner_cores: f64,
    pub learner_rss_mb: f64,
    /// `learner`, `replay` or `none`: which role ran out first.
    pub saturated: String,
    /// With `--stop-learner S`: transitions that entered the table while the learner was
    /// stopped, and the actors' share of that time spent paused.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub learner_stopped: Option<StoppedLearner>,
}

/// What a stopped learner let in (`--stop-learner`).
#[derive(Clone, Debug, Serialize)]
pub struct StoppedLearner {
    pub seconds: f64,
    /// Transitions that entered the table (held-back batches do not count).
    pub inserted_transitions: u64,
    pub paused_fraction: f64,
    /// The oldest the replay service's status got while the learner was stopped (now less its
    /// `t_ms`, as this bench's router last heard it, read at every pacing step): a serving loop
    /// stalled behind the frozen learner would let it grow past its one-second period.
    pub max_replay_status_age_s: f64,
}

/// Seconds of CPU time (user + system) and resident bytes of a process, from /proc.
pub(crate) fn usage(pid: u32) -> Option<(f64, f64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The fields after the command name (which may hold spaces) start after the last ')'.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    let statm = std::fs::read_to_string(format!("/proc/{pid}/statm")).ok()?;
    let pages: f64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some((ticks / 100.0, pages * 4096.0))
}

/// The child processes, killed when dropped.
pub(crate) struct Roles(pub Vec<Child>);

impl Roles {
    /// Stops every child: TERM, half a second, then KILL.
    pub fn stop(&mut self) {
        for c in &mut self.0 {
            let _ = Command::new("kill")
                .arg("-TERM")
                .arg(c.id().to_string())
                .status();
        }
        if !self.0.is_empty() {
            std::thread::sleep(Duration::from_millis(500));
        }
        for mut c in self.0.drain(..) {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Roles {
    fn drop(&mut self) {
        self.stop();
    }
}

pub(crate) fn spawn(config: &Path, role: &str, log: PathBuf) -> Result<Child> {
    spawn_as(config, &[role, "--id", "0"], log)
}

/// This binary as a child process with `config` and `args` (a role's subcommand and its
/// options), its output to `log`.
pub(crate) fn spawn_as(config: &Path, args: &[&str], log: PathBuf) -> Result<Child> {
    let exe = std::env::current_exe()?;
    let out = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    Command::new(exe)
        .arg("--config")
        .arg(config)
        .args(args)
        .stdin(Stdio::null())
        .stdout(out.try_clone()?)
        .stderr(out)
        .spawn()
        .with_context(|| format!("starting `{}`", args.join(" ")))
}

/// One synthetic actor: its session, publisher and sequence numbers.
pub(crate) struct Synthetic {
    _session: zenoh::Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    id: u32,
    next: u64,
    batch: Vec<Transition>,
}

impl Synthetic {
    pub fn new(cfg: &Config, keys: &Keys, id: u32, weights: &Fanout) -> Result<Synthetic> {
        let session = net::open(&cfg.net)?;
        let publisher = session
            .declare_publisher(keys.transitions(id))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        weights.listen(&session, keys)?;
        let batch = crate::bench::transitions(id, cfg.actor.publish_batch);
        Ok(Synthetic {
            _session: session,
            publisher,
            id,
            next: sequence::first(net::unix_ms()),
            batch,
        })
    }

    fn publish(&mut self) -> Result<()> {
        let bytes = wire::encode_transitions(self.id, self.next, &self.batch);
        self.next += 1;
        self.publisher
            .put(bytes)
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))
    }
}

/// Arrival times of each weights version at every synthetic actor.
#[derive(Clone, Default)]
pub(crate) struct Fanout(Arc<Mutex<BTreeMap<u64, Vec<Instant>>>>);

impl Fanout {
    fn listen(&self, session: &zenoh::Session, keys: &Keys) -> Result<()> {
        let arrivals = self.0.clone();
        let limits = wire::Limits::default();
        session
            .declare_subscriber(keys.weights())
            .callback(move |s| {
                if let Ok((_, wire::Message::Weights(w))) =
                    wire::decode(&s.payload().to_bytes(), &limits)
                    && let Ok(mut a) = arrivals.lock()
                {
                    a.entry(w.version).or_default().push(Instant::now());
                }
            })
            .background()
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))
    }

    /// First-to-last spread (ms) of each version every one of `n` sessions received.
    fn spreads(&self, n: usize) -> Vec<f64> {
        let a = self.0.lock().map(|a| a.clone()).unwrap_or_default();
        let mut out: Vec<f64> = a
            .values()
            .filter(|t| t.len() == n)
            .filter_map(|t| {
                let (lo, hi) = (t.iter().min()?, t.iter().max()?);
                Some((*hi - *lo).as_secs_f64() * 1e3)
            })
            .collect();
        out.sort_by(f64::total_cmp);
        out
    }
}

/// The run's configuration: the given one on a private router, the replay table snapshotting
/// rarely (the benches are about throughput and memory).
fn bench_config(
    base: &Config,
    name: &str,
    samples_per_insert: Option<f64>,
    endpoint: &str,
) -> Result<Config> {
    let mut cfg = base.clone();
    cfg.run.name = format!("bench-{name}-{}", std::process::id());
    cfg.run.dir = std::env::temp_dir()
        .join(&cfg.run.name)
        .display()
        .to_string();
    if let Some(spi) = samples_per_insert {
        cfg.replay.samples_per_insert = spi;
    }
    cfg.replay.snapshot_every_s = 3600.0;
    cfg.net.mode = NetMode::Client;
    cfg.net.connect = vec![endpoint.to_string()];
    cfg.net.listen = Vec::new();
    cfg.validate()?;
    Ok(cfg)
}

/// A private router (in this process), the replay service and the learner (child processes)
/// and N synthetic actor sessions. Dropping it stops the children and removes the run folder.
pub(crate) struct Stack {
    pub cfg: Config,
    pub roles: Roles,
    pub watch: Watch,
    pub fanout: Fanout,
    pub actors: Vec<Synthetic>,
    dir: PathBuf,
    router: zenoh::Session,
}

impl Stack {
    pub fn start(
        base: &Config,
        name: &str,
        samples_per_insert: Option<f64>,
        actors: usize,
    ) -> Result<Stack> {
        anyhow::ensure!(actors <= 1024, "--actors must be 1 to 1024");
        let endpoint = format!("tcp/127.0.0.1:{}", net::free_loopback_port()?);
        let cfg = bench_config(base, name, samples_per_insert, &endpoint)?;
        let mut router = cfg.net.clone();
        (router.mode, router.listen, router.connect) = (NetMode::Router, vec![endpoint], vec![]);
        let session = net::open(&router)?;
        let dir = PathBuf::from(&cfg.run.dir);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        let config_path = dir.join("config.toml");
        std::fs::write(&config_path, cfg.to_toml())?;
        let roles = Roles(vec![
            spawn(&config_path, "replay", dir.join("replay.log"))?,
            spawn(&config_path, "learner", dir.join("learner.log"))?,
        ]);
        let keys = Keys::new(&cfg.run.name).context("run name")?;
        let watch = Watch::start(&session, &keys)?;
        let fanout = Fanout::default();
        let actors = (0..actors)
            .map(|i| Synthetic::new(&cfg, &keys, i as u32, &fanout))
            .collect::<Result<Vec<_>>>()?;
        Ok(Stack {
            cfg,
            roles,
            watch,
            fanout,
            actors,
            dir,
            router: session,
        })
    }

    /// The run folder, where the roles' configuration and logs are.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The configuration file the roles read.
    pub fn config_path(&self) -> PathBuf {
        self.dir.join("config.toml")
    }

    /// The bench's own session: the router every role connects to.
    pub fn router(&self) -> &zenoh::Session {
        &self.router
    }

    /// Waits (up to 60 s) for the first statuses of the replay service and the learner.
    pub fn wait_for_statuses(&self) -> Result<()> {
        let deadline = Instant::now() + Duration::from_secs(60);
        while self.watch.now().is_none() {
            anyhow::ensure!(
                Instant::now() < deadline,
                "no status from the replay service and the learner within 60 s"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(())
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        self.roles.stop();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Runs the bench.
pub fn run(base: &Config, args: ScaleBenchArgs) -> Result<()> {
    anyhow::ensure!(args.actors >= 1, "--actors must be 1 to 1024");
    let mut stack = Stack::start(base, "scale", args.samples_per_insert, args.actors)?;
    let mut report = drive(&mut stack, &args)?;
    if args.stop_learner > 0.0 {
        report.learner_stopped = Some(stop_learner(&mut stack, args.stop_learner, args.rate)?);
    }
    drop(stack);
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}

/// The statuses of the replay service and the learner, and the flow signal.
pub(crate) struct Watch {
    replay: Arc<Mutex<Option<ReplayStatus>>>,
    learner: Arc<Mutex<Option<LearnerStatus>>>,
    blocked: Arc<AtomicBool>,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Watch {
    pub fn start(session: &zenoh::Session, keys: &Keys) -> Result<Watch> {
        let replay: Arc<Mutex<Option<ReplayStatus>>> = Arc::default();
        let learner: Arc<Mutex<Option<LearnerStatus>>> = Arc::default();
        let blocked = Arc::new(AtomicBool::new(false));
        let (r, l, b) = (replay.clone(), learner.clone(), blocked.clone());
        let status = session
            .declare_subscriber(keys.status_all())
            .callback(move |s| match RoleStatus::parse(&s.payload().to_bytes()) {
                Ok(RoleStatus::Replay(x)) => *r.lock().unwrap_or_else(|p| p.into_inner()) = Some(x),
                Ok(RoleStatus::Learner(x)) => {
                    *l.lock().unwrap_or_else(|p| p.into_inner()) = Some(x)
                }
                _ => {}
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let flow = session
            .declare_subscriber(keys.replay_flow())
            .callback(move |s| {
                if let Ok(f) = messages::parse::<Flow>(&s.payload().to_bytes()) {
                    b.store(f.insert_blocked, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(Watch {
            replay,
            learner,
            blocked,
            _subs: vec![status, flow],
        })
    }

    /// The replay service's last status.
    pub fn replay(&self) -> Option<ReplayStatus> {
        self.replay.lock().ok()?.clone()
    }

    pub fn now(&self) -> Option<(ReplayStatus, LearnerStatus)> {
        let r = self.replay.lock().ok()?.clone()?;
        let l = self.learner.lock().ok()?.clone()?;
        Some((r, l))
    }
}

/// How far behind its offered pace the [`Pacer`] may fall and still catch up.
const MAX_CATCH_UP: Duration = Duration::from_millis(100);

/// Publishes the actors' batches in turn at an offered rate, and waits while the replay
/// service asks them to.
pub(crate) struct Pacer {
    /// Batches per second, all actors together.
    per_sec: f64,
    start: Instant,
    sent: u64,
    next_actor: usize,
    /// Time spent waiting for the replay service.
    pub paused: Duration,
    /// Time the pacer fell behind by more than [`MAX_CATCH_UP`], not made up.
    lost: Duration,
}

impl Pacer {
    /// `rate` transitions per second from each of `actors`.
    pub fn new(cfg: &Config, rate: f64, actors: usize) -> Pacer {
        Pacer {
            per_sec: rate * actors as f64 / cfg.actor.publish_batch as f64,
            start: Instant::now(),
            sent: 0,
            next_actor: 0,
            paused: Duration::ZERO,
            lost: Duration::ZERO,
        }
    }

    pub fn elapsed(&self) -> Duration {
        self.start.elapsed()
    }

    /// Batches published so far.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Publishes the next batch if it is due, else sleeps a little (at most 5 ms).
    pub fn tick(&mut self, actors: &mut [Synthetic], watch: &Watch) -> Result<()> {
        if watch.blocked.load(Ordering::Relaxed) {
            // Measured, not assumed: on a busy machine a 2 ms sleep lasts longer, and the
            // uncounted rest would be sent as a burst when the replay service lets inserts on.
            let slept = Instant::now();
            std::thread::sleep(Duration::from_millis(2));
            self.paused += slept.elapsed();
            return Ok(());
        }
        // Offered pace: batch `sent` is due at `sent / per_sec` seconds, not counting pauses.
        let due = Duration::from_secs_f64(self.sent as f64 / self.per_sec);
        let active = self.start.elapsed() - self.paused - self.lost;
        if let Some(wait) = due.checked_sub(active) {
            std::thread::sleep(wait.min(Duration::from_millis(5)));
            return Ok(());
        }
        // A pacer that was not scheduled for a while (a busy machine) does not make up the lost
        // time in a burst, as actors stepping their environments would not: at most
        // `MAX_CATCH_UP` of batches is sent late, the rest of the debt is forgotten.
        if let Some(excess) = (active - due).checked_sub(MAX_CATCH_UP) {
            self.lost += excess;
        }
        let n = actors.len();
        actors[self.next_actor % n].publish()?;
        self.next_actor += 1;
        self.sent += 1;
        Ok(())
    }
}

/// Publishes at the offered rate for the warm-up and the measurement, and reports.
fn drive(stack: &mut Stack, args: &ScaleBenchArgs) -> Result<ScaleReport> {
    stack.wait_for_statuses()?;
    let Stack {
        cfg,
        roles,
        watch,
        fanout,
        actors,
        ..
    } = stack;
    let (warmup, measure) = (
        Duration::from_secs_f64(args.warmup),
        Duration::from_secs_f64(args.seconds),
    );
    let mut pacer = Pacer::new(cfg, args.rate, args.actors);
    let mut at_start = None;
    while pacer.elapsed() < warmup + measure {
        if at_start.is_none() && pacer.elapsed() >= warmup {
            let usage: Vec<_> = roles.0.iter().map(|c| usage(c.id())).collect();
            at_start = Some((Instant::now(), watch.now(), usage, pacer.paused));
        }
        pacer.tick(actors, watch)?;
    }
    let paused = pacer.paused;
    let (t0, s0, u0, p0) = at_start.context("the measurement never started")?;
    let (r0, l0) = s0.context("no status at the start")?;
    let (r1, l1) = watch.now().context("no status at the end")?;
    let u1: Vec<_> = roles.0.iter().map(|c| usage(c.id())).collect();
    let dt = t0.elapsed().as_secs_f64();
    let cores = |i: usize| match (u0[i], u1[i]) {
        (Some(a), Some(b)) => ((b.0 - a.0) / dt, b.1 / 1e6),
        _ => (f64::NAN, f64::NAN),
    };
    let (replay_cores, replay_rss_mb) = cores(0);
    let (learner_cores, learner_rss_mb) = cores(1);
    let spreads = fanout.spreads(args.actors);
    let q = |p: f64| {
        spreads
            .get(((spreads.len() as f64 * p) as usize).min(spreads.len().saturating_sub(1)))
            .copied()
            .unwrap_or(f64::NAN)
    };
    let updates = (l1.updates - l0.updates) as f64;
    let accepted = (r1.env_steps - r0.env_steps) as f64 / dt;
    let held = (r1.table.samples - r0.table.samples) as f64
        / (r1.table.inserts - r0.table.inserts).max(1) as f64;
    let saturated = if learner_cores > 0.85 {
        "learner"
    } else if replay_cores > 0.85 {
        "replay"
    } else {
        "none"
    };
    Ok(ScaleReport {
        actors: args.actors,
        samples_per_insert: cfg.replay.max_samples_per_insert(),
        samples_per_insert_bounds: cfg.replay.samples_per_insert_bounds.clone(),
        samples_per_insert_held: held,
        offered_per_actor: args.rate,
        offered_transitions_per_sec: args.rate * args.actors as f64,
        accepted_transitions_per_sec: accepted,
        gaps: r1.gaps(),
        rejected: r1.rejected.rejected,
        paused_fraction: (paused - p0).as_secs_f64() / dt,
        updates_per_sec: updates / dt,
        sample_wait_ms: (l1.time.sample_ms - l0.time.sample_ms) / updates.max(1.0),
        weights_fanout_ms_p50: q(0.5),
        weights_fanout_ms_max: spreads.last().copied().unwrap_or(f64::NAN),
        replay_cores,
        replay_rss_mb,
        learner_cores,
        learner_rss_mb,
        saturated: saturated.into(),
        learner_stopped: None,
    })
}

/// Stops the learner (SIGSTOP) for `seconds` while the actors go on offering `rate` transitions
/// per second each, then lets it go on (SIGCONT); counts what entered the replay table
/// meanwhile, from the replay service's answers to status queries just after the stop and at
/// the end (a published status may be a second old).
fn stop_learner(stack: &mut Stack, seconds: f64, rate: f64) -> Result<StoppedLearner> {
    let keys = Keys::new(&stack.cfg.run.name).context("run name")?;
    let inserts = |session: &zenoh::Session| -> Result<u64> {
        let key = keys.status(latentdrive_common::keys::Role::Replay, "0");
        let replies = session
            .get(&key)
            .timeout(Duration::from_secs(5))
            .wait()
            .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
        let reply = replies
            .recv_timeout(Duration::from_secs(6))
            .ok()
            .flatten()
            .with_context(|| format!("no answer on {key} within 5 s"))?;
        let sample = reply
            .into_result()
            .map_err(|e| anyhow::anyhow!("{key}: {e:?}"))?;
        match RoleStatus::parse(&sample.payload().to_bytes()) {
            Ok(RoleStatus::Replay(r)) => Ok(r.table.inserts),
            other => anyhow::bail!("{key}: not a replay status: {other:?}"),
        }
    };
    let Stack {
        cfg,
        roles,
        watch,
        actors,
        router: session,
        ..
    } = stack;
    let learner = roles.0[1].id().to_string();
    let signal = |sig: &str| -> Result<()> {
        let ok = Command::new("kill")
            .args([sig, &learner])
            .status()
            .with_context(|| format!("kill {sig}"))?
            .success();
        anyhow::ensure!(ok, "kill {sig} {learner} failed");
        Ok(())
    };
    signal("-STOP")?;
    let outcome = (|| {
        let before = inserts(session)?;
        let mut pacer = Pacer::new(cfg, rate, actors.len());
        let mut oldest = 0u64;
        while pacer.elapsed() < Duration::from_secs_f64(seconds) {
            pacer.tick(actors, watch)?;
            if let Some(r) = watch.replay() {
                oldest = oldest.max(net::unix_ms().saturating_sub(r.t_ms));
            }
        }
        let after = inserts(session)?;
        Ok(StoppedLearner {
            seconds,
            inserted_transitions: after - before,
            paused_fraction: pacer.paused.as_secs_f64() / seconds,
            max_replay_status_age_s: oldest as f64 / 1e3,
        })
    })();
    signal("-CONT")?;
    outcome
}
