//! `latentdrive bench …`: the distributed loop measured. `replay`, `learner` and `weights`:
//! its parts, here; [`loop_`]: the whole loop as `train` runs it; [`scale`]: many light actors
//! against one replay service and one learner; [`soak`]: the same for a long time, memory and
//! rates watched.

pub mod loop_;
pub mod scale;
pub mod soak;
pub mod soak_processes;

use crate::cli::{ReplayBenchArgs, WeightsBenchArgs};
use anyhow::{Context, Result};
use latentdrive_actor::service::{AcksIn, new_outbox};
use latentdrive_common::config::{Config, Delivery, NetMode};
use latentdrive_common::keys::Keys;
use latentdrive_common::net;
use latentdrive_common::status::ReplayStatus;
use latentdrive_common::transition::Transition;
use latentdrive_common::wire::{self, Limits, Message, WeightsMsg};
use latentdrive_learner::dqn::{Dqn, DqnConfig, bench_updates};
use latentdrive_learner::source::{RemoteReplay, SampleSource};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Serialize, serde::Deserialize)]
struct LearnerRun {
    threads: usize,
    updates_per_sec: f64,
}

/// DQN updates/s at the configuration's batch (`learner.batch_size`), network and action count
/// (the paper's setting by default: gradient clipping included). The thread count of the network backend is fixed per
/// process, so each count runs in a child process (`LATENTDRIVE_BENCH_THREADS`).
pub fn learner(config: &Config, json: bool) -> Result<()> {
    if let Ok(t) = std::env::var("LATENTDRIVE_BENCH_THREADS") {
        let threads: usize = t.parse().context("LATENTDRIVE_BENCH_THREADS")?;
        latentdrive_perception::encoder::set_threads(threads);
        let ups = bench_updates(
            &DqnConfig::from_config(config),
            config.learner.batch_size,
            4.0,
        );
        crate::outln!(
            "{}",
            serde_json::to_string(&LearnerRun {
                threads,
                updates_per_sec: ups
            })?
        )?;
        return Ok(());
    }
    let exe = std::env::current_exe()?;
    let mut runs = Vec::new();
    for threads in [1usize, 2] {
        // This very command line (its --config included), once per thread count.
        let out = std::process::Command::new(&exe)
            .args(std::env::args().skip(1))
            .env("LATENTDRIVE_BENCH_THREADS", threads.to_string())
            .output()
            .context("running the learner bench")?;
        anyhow::ensure!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let run: LearnerRun = serde_json::from_slice(&out.stdout).with_context(|| {
            format!(
                "the learner bench on {threads} thread(s) printed no rate: {}",
                String::from_utf8_lossy(&out.stdout)
            )
        })?;
        anyhow::ensure!(
            run.updates_per_sec > 0.0,
            "the learner bench on {threads} thread(s) made no update"
        );
        runs.push(run);
    }
    let batch = config.learner.batch_size;
    let best = runs
        .iter()
        .max_by(|a, b| a.updates_per_sec.total_cmp(&b.updates_per_sec))
        .context("no runs")?;
    if json {
        crate::outln!(
            "{}",
            serde_json::json!({"batch": batch, "updates_per_sec": best.updates_per_sec, "threads": best.threads, "runs": runs})
        )?;
    } else {
        for r in &runs {
            crate::outln!(
                "batch {batch}, {} thread(s): {:.0} updates/s",
                r.threads,
                r.updates_per_sec
            )?;
        }
    }
    Ok(())
}

/// `base` (the `--config` given, or the defaults) as a bench's own run: its name, a temporary
/// folder, a peer on a free loopback port.
fn bench_config(base: &Config, name: &str) -> Result<(Config, String)> {
    let port = net::free_loopback_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut cfg = base.clone();
    cfg.run.name = name.into();
    cfg.run.dir = std::env::temp_dir()
        .join(format!("latentdrive-bench-{name}-{}", std::process::id()))
        .display()
        .to_string();
    cfg.net.mode = NetMode::Peer;
    Ok((cfg, endpoint))
}

fn peer(cfg: &Config, listen: Option<&str>, connect: Option<&str>) -> Result<zenoh::Session> {
    let mut n = cfg.net.clone();
    n.listen = listen.map(|e| vec![e.to_string()]).unwrap_or_default();
    n.connect = connect.map(|e| vec![e.to_string()]).unwrap_or_default();
    Ok(net::open(&n)?)
}

/// `n` distinct transitions of `actor` (step `i`, a one-hot state), for benches and tests.
pub(crate) fn transitions(actor: u32, n: usize) -> Vec<Transition> {
    (0..n)
        .map(|i| {
            let mut t = Transition::zeroed();
            t.actor = actor;
            t.step = i as u32;
            t.state[i % 64] = 1.0;
            t
        })
        .collect()
}

/// Ingest from K publishers, then batches of `learner.batch_size` served (remote, several
/// requests in flight; and co-located, the same table in-process), with the configuration's
/// replay and learner settings but for `--capacity` and `--snapshot-every`.
pub fn replay(config: Config, args: ReplayBenchArgs) -> Result<()> {
    let (mut cfg, endpoint) = bench_config(&config, "bench-replay")?;
    cfg.replay.samples_per_insert = 0.0;
    cfg.replay.samples_per_insert_bounds = Vec::new();
    cfg.replay.capacity = args.capacity;
    cfg.replay.min_size = cfg.replay.min_size.min(args.capacity);
    anyhow::ensure!(
        args.snapshot_every.is_none_or(|s| s > 0.0),
        "--snapshot-every must be positive"
    );
    cfg.replay.snapshot_every_s = args.snapshot_every.unwrap_or(3600.0);
    cfg.validate().context("the bench's replay settings")?;
    let stop = Arc::new(AtomicBool::new(false));
    let mut replay_cfg = cfg.clone();
    replay_cfg.net.listen = vec![endpoint.clone()];
    let s2 = stop.clone();
    let replay = std::thread::spawn(move || latentdrive_replay::service::run(&replay_cfg, "0", s2));
    let keys = Keys::new(&cfg.run.name).context("run name")?;
    let observer = peer(&cfg, None, Some(&endpoint))?;
    // The replay service's newest status: accepted transitions and snapshots come from it.
    let last_status = Arc::new(std::sync::Mutex::new(None::<ReplayStatus>));
    let last = last_status.clone();
    let _st = observer
        .declare_subscriber(keys.status(latentdrive_common::keys::Role::Replay, "0"))
        .callback(move |s| {
            if let Ok(status) = serde_json::from_slice::<ReplayStatus>(&s.payload().to_bytes()) {
                *last.lock().unwrap_or_else(|e| e.into_inner()) = Some(status);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    std::thread::sleep(Duration::from_secs(2));
    let ingest = ingest_phase(&cfg, &keys, &endpoint, &args, &last_status)?;
    let snapshots_before = newest(&last_status).snapshots.taken;
    let sampled = sampling_phase(&cfg, &keys, &endpoint, args.seconds)?;
    // The status of the last second of sampling, then the service stops.
    std::thread::sleep(Duration::from_millis(1100));
    let snapshots = newest(&last_status).snapshots;
    stop.store(true, Ordering::SeqCst);
    let _ = replay.join();
    let colocated = colocated_phase(&cfg, args.seconds.min(2.0))?;
    let _ = std::fs::remove_dir_all(&cfg.run.dir);
    let report = serde_json::json!({
        "ingest_transitions_per_sec": ingest.per_sec,
        "batches_per_sec": sampled.per_sec,
        "colocated_batches_per_sec": colocated,
        "batch": cfg.learner.batch_size,
        "publishers": args.publishers,
        "delivery": cfg.actor.delivery,
        "transitions_sent": ingest.sent,
        "transitions_accepted": ingest.accepted,
        "all_accepted": ingest.accepted == ingest.sent,
        "refused_share": 1.0 - ingest.accepted as f64 / (ingest.sent as f64).max(1.0),
        "ingest_seconds": ingest.seconds,
        "messages_published": ingest.published,
        "resends": ingest.resends,
        "requests_in_flight": cfg.learner.requests_in_flight,
        "next_batch_wait_ms_p50": sampled.wait_ms(0.5),
        "next_batch_wait_ms_p90": sampled.wait_ms(0.9),
        "next_batch_wait_ms_p99": sampled.wait_ms(0.99),
        "next_batch_wait_ms_max": sampled.waits_ms.last().copied().unwrap_or(0.0),
        "capacity": args.capacity,
        "snapshot_every_s": args.snapshot_every,
        "snapshots_while_sampling": snapshots.taken.saturating_sub(snapshots_before),
        "snapshot_ms_max": snapshots.max_ms,
        "snapshot_pause_ms_max": snapshots.pause_ms_max,
        "snapshot_failures": snapshots.failed,
        "snapshot_bytes": snapshots.last_bytes,
    });
    if args.json {
        crate::outln!("{report}")?;
    } else {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}

/// What the ingest phase measured.
struct Ingested {
    /// Transitions made, each counted once (resends are not).
    sent: u64,
    accepted: u64,
    per_sec: f64,
    /// Messages published, resends included, and the times an outbox went back to resend.
    published: u64,
    resends: u64,
    seconds: f64,
}

/// How long the ingest phase waits, after its publishers stop making batches, for what they
/// sent to be accepted.
const INGEST_DRAIN: Duration = Duration::from_secs(60);
/// At most once, the accepted count unchanged this long: the rest was dropped.
const QUIET: Duration = Duration::from_secs(3);

/// `--publishers` sessions make batches of `actor.publish_batch` transitions for `--seconds`
/// and deliver them as actors do (`actor.delivery`: at least once, acknowledged, a full outbox
/// waits); the rate is what the replay service accepted over the time from the first batch
/// until the last was accepted (at least once, until every outbox is empty).
fn ingest_phase(
    cfg: &Config,
    keys: &Keys,
    endpoint: &str,
    args: &ReplayBenchArgs,
    last_status: &std::sync::Mutex<Option<ReplayStatus>>,
) -> Result<Ingested> {
    let t0 = Instant::now();
    let mut pubs = Vec::new();
    for k in 0..args.publishers {
        let session = peer(cfg, None, Some(endpoint))?;
        let (cfg, keys, seconds) = (cfg.clone(), keys.clone(), args.seconds);
        // Each thread hands its session back: closing a session drops what its queues still
        // hold, so the sessions stay open until every transition is counted.
        pubs.push(std::thread::spawn(
            move || -> Result<(zenoh::Session, Published)> {
                let published = publish(&session, &cfg, &keys, k as u32, seconds)?;
                Ok((session, published))
            },
        ));
    }
    let mut sessions = Vec::new();
    let mut total = Published::default();
    for p in pubs {
        let (session, published) = p
            .join()
            .map_err(|_| anyhow::anyhow!("publisher panicked"))??;
        sessions.push(session);
        total.made += published.made;
        total.messages += published.messages;
        total.resends += published.resends;
    }
    let at_least_once = cfg.actor.delivery == Delivery::AtLeastOnce;
    // At least once, an empty outbox means accepted and durable: the time is taken now. At
    // most once, the replay service's status says when the count stopped rising (its status
    // comes each second; what was dropped never comes, so 3 s without a rise end the wait).
    let mut seconds = t0.elapsed().as_secs_f64();
    let deadline = Instant::now() + INGEST_DRAIN;
    let (mut count, mut rose) = (newest(last_status).env_steps, Instant::now());
    while count < total.made && Instant::now() < deadline && rose.elapsed() < QUIET {
        std::thread::sleep(Duration::from_millis(20));
        let now = newest(last_status).env_steps;
        if now != count {
            (count, rose) = (now, Instant::now());
        }
    }
    if !at_least_once {
        seconds = (rose - t0).as_secs_f64();
    }
    drop(sessions);
    let accepted = newest(last_status).env_steps;
    Ok(Ingested {
        sent: total.made,
        accepted,
        per_sec: accepted as f64 / seconds.max(1e-3),
        published: total.messages,
        resends: total.resends,
        seconds,
    })
}

/// What one bench publisher did.
#[derive(Default)]
struct Published {
    made: u64,
    messages: u64,
    resends: u64,
}

/// One publisher: an actor's outbox, fed a batch whenever it has room for `seconds`, then
/// emptied (at least once: until everything is acknowledged as durable, within
/// [`INGEST_DRAIN`]).
fn publish(
    session: &zenoh::Session,
    cfg: &Config,
    keys: &Keys,
    id: u32,
    seconds: f64,
) -> Result<Published> {
    let publisher = session
        .declare_publisher(keys.transitions(id))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let acks = AcksIn::subscribe(session, keys, id)?;
    let mut outbox = new_outbox(cfg, id);
    let data = transitions(id, cfg.actor.publish_batch);
    let mut done = Published::default();
    let start = Instant::now();
    let drain_until = start + Duration::from_secs_f64(seconds) + INGEST_DRAIN;
    loop {
        let making = start.elapsed().as_secs_f64() < seconds;
        if !making && (outbox.is_empty() || Instant::now() >= drain_until) {
            break;
        }
        if making && !outbox.is_full() {
            outbox.extend(data.iter().cloned());
            done.made += data.len() as u64;
        }
        let now = Instant::now();
        if let Some((replay, ack)) = acks.take() {
            outbox.on_ack(replay, ack, now);
        }
        outbox.tick(now);
        let sent = outbox.send(now, |bytes| publisher.put(bytes.to_vec()).wait());
        let sent = sent.map_err(|e| anyhow::anyhow!("{e}"))?;
        done.messages += sent;
        if sent == 0 && (outbox.is_full() || !making) {
            // Waiting for acknowledgements.
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    done.resends = outbox.resends;
    Ok(done)
}

/// What the sampling phase measured.
struct Sampled {
    per_sec: f64,
    /// The wait for each batch, sorted.
    waits_ms: Vec<f64>,
}

impl Sampled {
    fn wait_ms(&self, q: f64) -> f64 {
        let i =
            ((self.waits_ms.len() as f64 * q) as usize).min(self.waits_ms.len().saturating_sub(1));
        self.waits_ms.get(i).copied().unwrap_or(0.0)
    }
}

/// A learner's session samples batches from the service for `seconds`.
fn sampling_phase(cfg: &Config, keys: &Keys, endpoint: &str, seconds: f64) -> Result<Sampled> {
    let learner_session = peer(cfg, None, Some(endpoint))?;
    let mut remote = RemoteReplay::new(
        &learner_session,
        keys,
        cfg.learner.batch_size,
        cfg.learner.requests_in_flight,
        3,
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let t1 = Instant::now();
    let mut served = 0u64;
    let mut waits_ms = Vec::new();
    // The wait for each batch runs from the previous batch (or the start): `next_batch` gives
    // up after a short wait and is called again, so one call's time would hide a long stall.
    let mut since = Instant::now();
    while t1.elapsed().as_secs_f64() < seconds {
        if remote
            .next_batch()
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .is_some()
        {
            served += 1;
            waits_ms.push(since.elapsed().as_secs_f64() * 1e3);
            since = Instant::now();
        }
    }
    waits_ms.sort_by(f64::total_cmp);
    Ok(Sampled {
        per_sec: served as f64 / t1.elapsed().as_secs_f64(),
        waits_ms,
    })
}

/// Batches/s sampled in-process from a table of the bench's capacity, for `seconds`.
fn colocated_phase(cfg: &Config, seconds: f64) -> Result<f64> {
    let mut table = latentdrive_replay::ingest::Ingest::open(&cfg.replay, 3, None)?;
    for (k, chunk) in transitions(0, cfg.replay.capacity).chunks(64).enumerate() {
        table.on_transitions(&wire::encode_transitions(0, k as u64, chunk))?;
    }
    let t2 = Instant::now();
    let mut local = 0u64;
    while t2.elapsed().as_secs_f64() < seconds {
        if table.sample(cfg.learner.batch_size).is_ok() {
            local += 1;
        }
    }
    Ok(local as f64 / t2.elapsed().as_secs_f64())
}

/// The figures of the newest status heard (zeros before the first).
struct Heard {
    env_steps: u64,
    snapshots: latentdrive_common::status::SnapshotStats,
}

fn newest(status: &std::sync::Mutex<Option<ReplayStatus>>) -> Heard {
    let guard = status.lock().unwrap_or_else(|e| e.into_inner());
    Heard {
        env_steps: guard.as_ref().map_or(0, |s| s.env_steps),
        snapshots: guard
            .as_ref()
            .map(|s| s.snapshots.clone())
            .unwrap_or_default(),
    }
}

/// `actors` sessions that decode every weights message and build their policy from it, each
/// sending `(version, when applied)` to `tx`.
fn weight_listeners(
    cfg: &Config,
    keys: &Keys,
    endpoint: &str,
    actors: usize,
    tx: &mpsc::Sender<(u64, Instant)>,
) -> Result<Vec<(zenoh::Session, zenoh::pubsub::Subscriber<()>)>> {
    let mut subs = Vec::new();
    for _ in 0..actors {
        let s = peer(cfg, None, Some(endpoint))?;
        let tx = tx.clone();
        let limits = Limits::default();
        let sub = s
            .declare_subscriber(keys.weights())
            .callback(move |sample| {
                if let Ok((_, Message::Weights(w))) =
                    wire::decode(&sample.payload().to_bytes(), &limits)
                    && latentdrive_policy::QPolicy::from_any_bytes(
                        &w.safetensors,
                        w.num_actions as usize,
                    )
                    .is_ok()
                {
                    let _ = tx.send((w.version, Instant::now()));
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        subs.push((s, sub));
    }
    Ok(subs)
}

/// Weight broadcast latency: the learner publishes; N actors decode and build their policy;
/// publish → applied, per broadcast and actor.
pub fn weights(config: Config, args: WeightsBenchArgs) -> Result<()> {
    let (cfg, endpoint) = bench_config(&config, "bench-weights")?;
    let keys = Keys::new(&cfg.run.name).context("run name")?;
    let learner = peer(&cfg, Some(&endpoint), None)?;
    let mut sent_at: std::collections::HashMap<u64, Instant> = std::collections::HashMap::new();
    let (tx, rx) = mpsc::channel::<(u64, Instant)>();
    let _actors = weight_listeners(&cfg, &keys, &endpoint, args.actors, &tx)?;
    std::thread::sleep(Duration::from_secs(2));
    let dqn_cfg = DqnConfig::from_config(&cfg);
    let num_actions = u8::try_from(dqn_cfg.num_actions).context("sim.actions")?;
    let dqn = Dqn::new(dqn_cfg)?;
    let publisher = learner
        .declare_publisher(keys.weights())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let payload = dqn.online_bytes();
    let mut latencies = Vec::new();
    // Publish → applied, for every delivery reported so far.
    let drain = |sent_at: &std::collections::HashMap<u64, Instant>, latencies: &mut Vec<f64>| {
        while let Ok((ver, at)) = rx.try_recv() {
            if let Some(t) = sent_at.get(&ver) {
                latencies.push(at.duration_since(*t).as_secs_f64() * 1e3);
            }
        }
    };
    for v in 1..=args.broadcasts as u64 {
        let bytes = wire::encode(
            0,
            v,
            &Message::Weights(WeightsMsg {
                version: v,
                updates: v * 256,
                num_actions,
                safetensors: payload.clone(),
            }),
        );
        sent_at.insert(v, Instant::now());
        publisher
            .put(bytes)
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        std::thread::sleep(Duration::from_millis(20));
        drain(&sent_at, &mut latencies);
    }
    std::thread::sleep(Duration::from_millis(500));
    drain(&sent_at, &mut latencies);
    latencies.sort_by(f64::total_cmp);
    let q = |p: f64| {
        latencies
            .get(((latencies.len() as f64 * p) as usize).min(latencies.len().saturating_sub(1)))
            .copied()
            .unwrap_or(f64::NAN)
    };
    let report = serde_json::json!({
        "actors": args.actors,
        "broadcasts": args.broadcasts,
        "deliveries": latencies.len(),
        "expected_deliveries": args.actors * args.broadcasts,
        "weights_bytes": payload.len(),
        "latency_ms_p50": q(0.5),
        "latency_ms_p99": q(0.99),
        "latency_ms_max": latencies.last().copied().unwrap_or(f64::NAN),
    });
    if args.json {
        crate::outln!("{report}")?;
    } else {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}
