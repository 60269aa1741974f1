//! `latentdrive bench soak --processes --actors 16 --envs 1`: the soak with real actor
//! processes (`latentdrive actor`, rendering and encoding) instead of synthetic sessions. On top
//! of the soak's report it fits every actor process's resident memory, and at the end it stops
//! the actors (SIGTERM: each flushes its outbox and waits for the acknowledgements) and checks
//! delivery end to end: every transition an actor made into a message was accepted by the
//! replay service exactly once.

use crate::bench::scale::{Stack, spawn_as, usage};
use crate::bench::soak::{self, SoakReport, SoakSample};
use crate::cli::SoakBenchArgs;
use anyhow::{Context, Result};
use latentdrive_common::config::Config;
use latentdrive_common::keys::Keys;
use latentdrive_common::net;
use latentdrive_common::status::{ActorRecord, ActorStatus, ReplayStatus, RoleStatus};
use serde::Serialize;
use std::collections::BTreeMap;
use std::process::Child;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// What the process soak prints: the soak's report and, per actor process, its memory and
/// its delivery.
#[derive(Clone, Debug, Serialize)]
pub struct ProcessSoakReport {
    #[serde(flatten)]
    pub soak: SoakReport,
    pub envs_per_actor: usize,
    pub actor_memory: Vec<Memory>,
    pub delivery: Vec<Delivery>,
    /// Transitions made into messages and never accepted, all actors.
    pub lost: u64,
    /// Transitions accepted more often than they were made, all actors.
    pub taken_twice: u64,
}

/// One process's resident memory over the measurement.
#[derive(Clone, Debug, Serialize)]
pub struct Memory {
    pub process: String,
    pub rss_mb_start: f64,
    pub rss_mb_end: f64,
    pub rss_mb_per_min: f64,
}

/// One actor's delivery, from its last status and the replay service's record of it.
#[derive(Clone, Debug, Serialize)]
pub struct Delivery {
    pub actor: u32,
    pub env_steps: u64,
    /// Transitions it made into messages.
    pub made: u64,
    /// Transitions the replay service accepted from it (inserted, or held back for the rate
    /// limiter).
    pub accepted: u64,
    /// Messages missing at the replay service, by sequence number.
    pub gaps: u64,
    /// Resent messages the replay service already held (dropped there, not taken twice).
    pub duplicates_dropped: u64,
    pub resends: u64,
    /// When it stopped: messages still in its outbox, those of them sent but not yet
    /// acknowledged, and messages its outbox dropped over the run.
    pub left_in_outbox: usize,
    pub unacked: usize,
    pub dropped_batches: u64,
}

/// How long the stopped actors have to leave (each waits at most 5 s for acknowledgements).
const LEAVE: Duration = Duration::from_secs(20);

/// Runs the process soak.
pub fn run(base: &Config, args: SoakBenchArgs) -> Result<()> {
    anyhow::ensure!(
        (1..=64).contains(&args.actors),
        "--processes: --actors must be 1 to 64"
    );
    anyhow::ensure!(args.envs >= 1, "--envs must be at least 1");
    let mut base = base.clone();
    base.actor.envs = args.envs;
    let mut stack = Stack::start(&base, "soak", args.samples_per_insert, 0)?;
    let actors = Actors::subscribe(&stack)?;
    let config = stack.config_path();
    for id in 0..args.actors {
        let id = id.to_string();
        let log = stack.dir().join(format!("actor-{id}.log"));
        let child = spawn_as(
            &config,
            &["actor", "--id", &id, "--actors", &args.actors.to_string()],
            log,
        )?;
        stack.roles.0.push(child);
    }
    stack.wait_for_statuses()?;
    let (samples, actor_rss) = drive(&stack, &args)?;
    let (left, replay) = stop_actors(&mut stack, &actors)?;
    let spi = stack.cfg.replay.samples_per_insert;
    let batch = stack.cfg.actor.publish_batch;
    drop(stack);
    let report = report(&args, &samples, &actor_rss, spi, batch, &left, &replay)?;
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?)?;
    }
    if args.check && !report.soak.failures.is_empty() {
        anyhow::bail!("soak failed: {}", report.soak.failures.join("; "));
    }
    Ok(())
}

/// Samples the roles once a second until the end: the soak's sample and every actor process's
/// resident memory (MB).
fn drive(stack: &Stack, args: &SoakBenchArgs) -> Result<(Vec<SoakSample>, Vec<Vec<f64>>)> {
    let total = Duration::from_secs_f64(args.warmup + args.seconds);
    let progress = crate::progress::Progress::new(total.as_secs(), "soak seconds");
    let mut csv = match &args.csv {
        Some(path) => Some(soak::Csv::create(path)?),
        None => None,
    };
    let start = Instant::now();
    let (mut samples, mut actor_rss) = (Vec::new(), Vec::new());
    let mut next = Duration::ZERO;
    while start.elapsed() < total {
        let s = soak::sample(stack, start)?;
        if let Some(csv) = csv.as_mut() {
            csv.row(&s)?;
        }
        samples.push(s);
        actor_rss.push(
            stack.roles.0[2..]
                .iter()
                .enumerate()
                .map(|(i, c)| {
                    usage(c.id())
                        .map(|u| u.1 / 1e6)
                        .with_context(|| format!("actor {i} exited (see its log)"))
                })
                .collect::<Result<Vec<f64>>>()?,
        );
        progress.set(start.elapsed().as_secs());
        next += Duration::from_secs(1);
        if let Some(wait) = next.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
    }
    progress.finish();
    Ok((samples, actor_rss))
}

/// The actors' statuses as this bench's router hears them, by id.
struct Actors {
    last: Arc<Mutex<BTreeMap<u32, ActorStatus>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Actors {
    fn subscribe(stack: &Stack) -> Result<Actors> {
        let keys = Keys::new(&stack.cfg.run.name).context("run name")?;
        let last: Arc<Mutex<BTreeMap<u32, ActorStatus>>> = Arc::default();
        let into = last.clone();
        let sub = stack
            .router()
            .declare_subscriber(keys.status_all())
            .callback(move |s| {
                if let Ok(RoleStatus::Actor(a)) = RoleStatus::parse(&s.payload().to_bytes())
                    && let Ok(mut m) = into.lock()
                {
                    m.insert(a.id, a);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(Actors { last, _sub: sub })
    }

    fn now(&self) -> BTreeMap<u32, ActorStatus> {
        self.last.lock().map(|m| m.clone()).unwrap_or_default()
    }
}

/// Stops the actor processes (SIGTERM), waits for them to leave, then for a replay status
/// taken after the last left; returns every actor's last status and that replay status.
fn stop_actors(
    stack: &mut Stack,
    actors: &Actors,
) -> Result<(BTreeMap<u32, ActorStatus>, ReplayStatus)> {
    let children: Vec<Child> = stack.roles.0.drain(2..).collect();
    for c in &children {
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
    }
    let deadline = Instant::now() + LEAVE;
    for mut c in children {
        loop {
            match c.try_wait()? {
                Some(_) => break,
                None if Instant::now() >= deadline => {
                    let _ = c.kill();
                    let _ = c.wait();
                    anyhow::bail!("an actor did not leave within {} s", LEAVE.as_secs())
                }
                None => std::thread::sleep(Duration::from_millis(50)),
            }
        }
    }
    let left = net::unix_ms();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(r) = stack.watch.replay()
            && r.t_ms >= left + 500
        {
            return Ok((actors.now(), r));
        }
        anyhow::ensure!(
            Instant::now() < deadline,
            "no replay status within 10 s of the actors leaving"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Each actor's delivery: what its last status says it made against what the replay service
/// accepted from it.
fn deliveries(
    n: usize,
    left: &BTreeMap<u32, ActorStatus>,
    records: &BTreeMap<u32, ActorRecord>,
) -> Result<Vec<Delivery>> {
    (0..n as u32)
        .map(|id| {
            let a = left
                .get(&id)
                .with_context(|| format!("no status from actor {id}"))?;
            let r = records.get(&id).cloned().unwrap_or_default();
            Ok(Delivery {
                actor: id,
                env_steps: a.env_steps,
                made: a.transitions_sent,
                accepted: r.transitions,
                gaps: r.gaps,
                duplicates_dropped: r.duplicates,
                resends: a.resends,
                left_in_outbox: a.outbox_batches,
                unacked: a.unacked_batches,
                dropped_batches: a.dropped_batches,
            })
        })
        .collect()
}

fn report(
    args: &SoakBenchArgs,
    samples: &[SoakSample],
    actor_rss: &[Vec<f64>],
    samples_per_insert: f64,
    batch: usize,
    left: &BTreeMap<u32, ActorStatus>,
    replay: &ReplayStatus,
) -> Result<ProcessSoakReport> {
    let mut soak = soak::report(args, samples, samples_per_insert, batch)?;
    let start = samples.partition_point(|s| s.t_s < args.warmup);
    let minutes = soak.measured_s / 60.0;
    let actor_memory: Vec<Memory> = (0..args.actors)
        .map(|i| {
            let points: Vec<(f64, f64)> = samples[start..]
                .iter()
                .zip(&actor_rss[start..])
                .map(|(s, r)| (s.t_s, r[i]))
                .collect();
            Memory {
                process: format!("actor-{i}"),
                rss_mb_start: points.first().map_or(0.0, |p| p.1),
                rss_mb_end: points.last().map_or(0.0, |p| p.1),
                rss_mb_per_min: soak::slope(&points) * 60.0,
            }
        })
        .collect();
    for m in &actor_memory {
        soak.failures.extend(soak::memory_failure(
            &m.process,
            m.rss_mb_per_min,
            m.rss_mb_start,
            minutes,
        ));
    }
    // Real actors are not paced: they step as fast as they can and the limiter lets them.
    soak.offered_per_actor = f64::NAN;
    let delivery = deliveries(args.actors, left, &replay.actors)?;
    let (lost, taken_twice) = losses(&delivery);
    soak.failures.extend(delivery_failures(&delivery));
    Ok(ProcessSoakReport {
        soak,
        envs_per_actor: args.envs,
        actor_memory,
        delivery,
        lost,
        taken_twice,
    })
}

/// Transitions made and never accepted, and accepted more often than made, all actors.
fn losses(delivery: &[Delivery]) -> (u64, u64) {
    delivery.iter().fold((0, 0), |(lost, twice), d| {
        (
            lost + d.made.saturating_sub(d.accepted),
            twice + d.accepted.saturating_sub(d.made),
        )
    })
}

/// An actor whose transitions were not all accepted exactly once, or that dropped messages
/// from its outbox. (Messages it still held unacknowledged when it left are not a failure
/// when the replay service has them: batches held back for the rate limiter are acknowledged
/// only once inserted and logged.)
fn delivery_failures(delivery: &[Delivery]) -> Vec<String> {
    delivery
        .iter()
        .filter(|d| d.made != d.accepted || d.gaps > 0 || d.dropped_batches > 0)
        .map(|d| {
            format!(
                "actor {}: made {} transitions, {} accepted, {} gaps, {} dropped",
                d.actor, d.made, d.accepted, d.gaps, d.dropped_batches
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_transition_accepted_once_passes_and_anything_else_fails() {
        let mut left = BTreeMap::new();
        for id in 0..3 {
            let mut a = ActorStatus::new(id, 1);
            a.transitions_sent = 640;
            left.insert(id, a);
        }
        let record = |transitions, gaps| ActorRecord {
            transitions,
            gaps,
            duplicates: 2,
            ..ActorRecord::default()
        };
        let mut records: BTreeMap<u32, ActorRecord> =
            (0..3).map(|id| (id, record(640, 0))).collect();
        let d = deliveries(3, &left, &records).unwrap();
        assert_eq!(losses(&d), (0, 0));
        assert!(delivery_failures(&d).is_empty());
        assert_eq!(d[1].duplicates_dropped, 2);

        // One batch of 64 never arrived at actor 1, actor 2's was taken twice, and actor 0
        // dropped one from its outbox.
        records.insert(1, record(576, 1));
        records.insert(2, record(704, 0));
        left.get_mut(&0).unwrap().dropped_batches = 1;
        let d = deliveries(3, &left, &records).unwrap();
        assert_eq!(losses(&d), (64, 64));
        let failures = delivery_failures(&d);
        assert_eq!(failures.len(), 3, "{failures:?}");
        assert!(failures[1].starts_with("actor 1: made 640 transitions, 576 accepted, 1 gaps"));

        // An actor never heard from is an error, not a pass.
        left.remove(&2);
        assert!(deliveries(3, &left, &records).is_err());
        // Nor is one the replay service never heard from: nothing accepted.
        records.remove(&1);
        left.insert(2, ActorStatus::new(2, 1));
        let d = deliveries(3, &left, &records).unwrap();
        assert_eq!(d[1].accepted, 0);
        assert_eq!(losses(&d).0, 640);
    }
}
