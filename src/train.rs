//! `latentdrive train`: the whole system on one machine. An embedded zenoh router, the replay
//! service, the learner and K actors — as child processes (the default; each is the same
//! `latentdrive replay|learner|actor` a user would start on another host) or as threads of this
//! process (`--in-process`, the same code paths) — plus a live progress line, a run folder
//! (configuration, metrics CSVs, PNG plots, checkpoints, logs) and a supervisor that restarts
//! a role that dies.

use crate::plots::{Series, line_chart, moving_average};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use latentdrive_common::config::{Config, NetMode};
use latentdrive_common::keys::Keys;
use latentdrive_common::messages::{self, EpisodeSummary};
use latentdrive_common::net;
use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// How `train` runs the roles.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Threads of this process instead of child processes.
    pub in_process: bool,
    /// The learner resumes from its newest checkpoint, the replay service from its snapshot.
    pub resume: bool,
    /// Set when several runs share the terminal (`experiment --jobs`): no progress bar, and
    /// every progress line starts with this label.
    pub label: Option<String>,
}

/// What a finished run reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainSummary {
    pub env_steps: u64,
    pub episodes: u64,
    pub updates: u64,
    pub seconds: f64,
    pub recent_success_rate: f64,
    pub run_dir: String,
    pub checkpoint: Option<String>,
}

/// The latest status of every role, and every episode summary, as seen on the network.
#[derive(Default)]
struct Observed {
    status: BTreeMap<String, serde_json::Value>,
    episodes: Vec<EpisodeSummary>,
    new_episodes: Vec<EpisodeSummary>,
}

fn num(v: &serde_json::Value, key: &str) -> f64 {
    v.get(key).and_then(|x| x.as_f64()).unwrap_or(0.0)
}

enum Worker {
    Process {
        child: Child,
        cmd: Vec<String>,
        log: PathBuf,
        restarts: u32,
        last_start: Instant,
    },
    Thread(Option<std::thread::JoinHandle<()>>),
}

fn spawn_child(exe: &Path, args: &[String], log: &Path) -> Result<Child> {
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let err = out.try_clone()?;
    Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .with_context(|| format!("starting {} {}", exe.display(), args.join(" ")))
}

/// Asks a child to stop (SIGTERM), then kills it if it has not stopped within `patience`.
fn stop_child(child: &mut Child, patience: Duration) {
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status();
    let deadline = Instant::now() + patience;
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// Runs the whole system until `cfg.run.max_steps` environment steps (all actors together)
/// or until `shutdown` is set.
pub fn train(
    mut cfg: Config,
    opts: TrainOptions,
    shutdown: Arc<AtomicBool>,
) -> Result<TrainSummary> {
    let run_dir = PathBuf::from(&cfg.run.dir);
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let keys = Keys::new(&cfg.run.name).context("run.name")?;

    // The network: an embedded router on loopback, unless the configuration names one.
    let (session, role_net) = if cfg.net.connect.is_empty() && cfg.net.mode != NetMode::Client {
        let port = net::free_loopback_port().context("finding a free port")?;
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut router = cfg.net.clone();
        router.mode = NetMode::Router;
        router.listen = vec![endpoint.clone()];
        let session = net::open(&router)?;
        let mut roles = cfg.net.clone();
        roles.mode = NetMode::Client;
        roles.connect = vec![endpoint];
        roles.listen = Vec::new();
        (session, roles)
    } else {
        (net::open(&cfg.net)?, cfg.net.clone())
    };
    // The run folder keeps the configuration as given, so that `--config <run>/config.toml
    // train --resume` works again later; the roles get theirs, wired to this run's router.
    let user_config = run_dir.join("config.toml");
    std::fs::write(&user_config, cfg.to_toml())
        .with_context(|| format!("writing {}", user_config.display()))?;
    cfg.net = role_net;
    let config_path = logs.join("roles.toml");
    std::fs::write(&config_path, cfg.to_toml())
        .with_context(|| format!("writing {}", config_path.display()))?;
    let label = opts
        .label
        .as_deref()
        .map(|l| format!("{l} "))
        .unwrap_or_default();
    crate::progress!(
        "{label}run folder {}, network {}",
        run_dir.display(),
        cfg.net.connect.join(", ")
    );

    // What the roles say.
    let observed = Arc::new(Mutex::new(Observed::default()));
    let obs = observed.clone();
    let _status = session
        .declare_subscriber(keys.status_all())
        .callback(move |s| {
            if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&s.payload().to_bytes())
                && let Ok(mut o) = obs.lock()
            {
                o.status.insert(s.key_expr().as_str().to_string(), v);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let obs = observed.clone();
    let _episodes = session
        .declare_subscriber(keys.episodes_all())
        .callback(
            move |s| match messages::parse::<EpisodeSummary>(&s.payload().to_bytes()) {
                Ok(e) => {
                    if let Ok(mut o) = obs.lock() {
                        o.new_episodes.push(e);
                    }
                }
                Err(e) => tracing::warn!(error = %e, "rejected an episode summary"),
            },
        )
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;

    // The roles.
    let exe = std::env::current_exe().context("locating the latentdrive executable")?;
    let base = vec!["--config".to_string(), config_path.display().to_string()];
    let mut roles: Vec<(String, Vec<String>)> = vec![(
        "replay-0".into(),
        ["replay", "--id", "0"].map(String::from).to_vec(),
    )];
    let mut learner = vec!["learner".to_string(), "--id".into(), "0".into()];
    if opts.resume {
        learner.push("--resume".into());
    }
    roles.push(("learner-0".into(), learner));
    for i in 0..cfg.run.actors {
        roles.push((
            format!("actor-{i}"),
            vec![
                "actor".into(),
                "--id".into(),
                i.to_string(),
                "--actors".into(),
                cfg.run.actors.to_string(),
            ],
        ));
    }
    let child_stop = Arc::new(AtomicBool::new(false));
    let mut workers: Vec<(String, Worker)> = Vec::new();
    for (name, args) in &roles {
        let log = logs.join(format!("{name}.log"));
        let worker = if opts.in_process {
            Worker::Thread(Some(spawn_thread(&cfg, args, child_stop.clone())?))
        } else {
            let mut full = base.clone();
            full.extend(args.iter().cloned());
            Worker::Process {
                child: spawn_child(&exe, &full, &log)?,
                cmd: full,
                log,
                restarts: 0,
                last_start: Instant::now(),
            }
        };
        workers.push((name.clone(), worker));
    }

    // Progress, CSV, plots, supervision.
    let bar = if opts.label.is_some() {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(cfg.run.max_steps.max(1))
    };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let csv_path = run_dir.join("episodes.csv");
    // A resumed run continues its learning curve; a fresh one (even in a folder an earlier,
    // unfinished attempt left behind) starts a new one.
    let new_csv = !opts.resume || !csv_path.exists();
    let mut csv = if new_csv {
        std::fs::File::create(&csv_path)
    } else {
        std::fs::OpenOptions::new().append(true).open(&csv_path)
    }
    .with_context(|| format!("opening {}", csv_path.display()))?;
    if new_csv {
        writeln!(
            csv,
            "t_ms,actor,env,episode,track,weather,seed,return,length,crashed,success,own_lane_fraction,mean_abs_dsteer,epsilon,policy_version,env_steps"
        )?;
    }
    let started = Instant::now();
    let mut last_plot = Instant::now();
    // Without a terminal (logs, CI, docker) or with a label the bar is hidden: print the line
    // now and then.
    let tty = opts.label.is_none() && std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_line = Instant::now();
    let mut recent: VecDeque<bool> = VecDeque::new();
    let (mut env_steps, mut updates, mut episodes) = (0u64, 0u64, 0u64);
    loop {
        std::thread::sleep(Duration::from_millis(250));
        let (line, done) = {
            let mut o = observed
                .lock()
                .map_err(|_| anyhow::anyhow!("monitor state poisoned"))?;
            let fresh = std::mem::take(&mut o.new_episodes);
            for e in &fresh {
                writeln!(
                    csv,
                    "{},{},{},{},{},{},{},{:.3},{},{},{},{:.4},{:.4},{:.4},{},{}",
                    e.t_ms,
                    e.actor,
                    e.env,
                    e.episode,
                    e.track,
                    e.weather,
                    e.seed,
                    e.ret,
                    e.length,
                    e.crashed,
                    e.success,
                    e.own_lane_fraction,
                    e.mean_abs_dsteer,
                    e.epsilon,
                    e.policy_version,
                    e.env_steps
                )?;
                recent.push_back(e.success);
                if recent.len() > 100 {
                    recent.pop_front();
                }
            }
            episodes += fresh.len() as u64;
            o.episodes.extend(fresh);
            let find = |role: &str| -> Vec<&serde_json::Value> {
                let p = format!("{}/status/{role}/", keys.prefix());
                o.status
                    .iter()
                    .filter(|(k, _)| k.starts_with(&p))
                    .map(|(_, v)| v)
                    .collect()
            };
            if let Some(r) = find("replay").first() {
                env_steps = num(r, "env_steps") as u64;
            }
            let (mut ups, mut loss) = (0.0, 0.0);
            if let Some(l) = find("learner").first() {
                updates = num(l, "updates") as u64;
                ups = num(l, "updates_per_sec");
                loss = num(l, "loss");
            }
            let actors = find("actor");
            let eps: Vec<f64> = actors.iter().map(|a| num(a, "epsilon")).collect();
            let sps: f64 = actors.iter().map(|a| num(a, "steps_per_sec")).sum();
            let epsilon = eps.iter().sum::<f64>() / eps.len().max(1) as f64;
            let success = recent.iter().filter(|s| **s).count() as f64 / recent.len().max(1) as f64;
            let line = format!(
                "| {episodes} episodes | ε {epsilon:.3} | success {:.0}% | {sps:.0} steps/s | {updates} updates ({ups:.0}/s) | loss {loss:.4}",
                success * 100.0
            );
            (
                line,
                cfg.run.max_steps > 0 && env_steps >= cfg.run.max_steps,
            )
        };
        bar.set_position(env_steps);
        if !tty && last_line.elapsed() >= Duration::from_secs(10) {
            last_line = Instant::now();
            crate::progress!(
                "{label}[{:>5.0} s] {env_steps}/{} steps {line}",
                started.elapsed().as_secs_f64(),
                cfg.run.max_steps
            );
        }
        bar.set_message(line);
        supervise(&mut workers, &exe, &shutdown)?;
        if last_plot.elapsed() >= Duration::from_secs(30) {
            last_plot = Instant::now();
            if let Err(e) = write_plots(&run_dir, &observed) {
                tracing::warn!(error = %e, "plots not written");
            }
        }
        if done || shutdown.load(Ordering::SeqCst) {
            break;
        }
    }
    bar.finish();

    // Stop: actors first (they flush), then the learner (final checkpoint), then the replay
    // service (final snapshot).
    child_stop.store(true, Ordering::SeqCst);
    for prefix in ["actor", "learner", "replay"] {
        for (name, w) in workers.iter_mut().filter(|(n, _)| n.starts_with(prefix)) {
            match w {
                Worker::Process { child, .. } => stop_child(child, Duration::from_secs(20)),
                Worker::Thread(h) => {
                    if let Some(h) = h.take() {
                        let _ = h.join();
                    }
                }
            }
            tracing::debug!(role = %name, "stopped");
        }
    }
    write_plots(&run_dir, &observed)?;
    let checkpoint = latentdrive_learner::service::checkpoints(&cfg)
        .pop()
        .map(|p| p.display().to_string());
    let success = recent.iter().filter(|s| **s).count() as f64 / recent.len().max(1) as f64;
    Ok(TrainSummary {
        env_steps,
        episodes,
        updates,
        seconds: started.elapsed().as_secs_f64(),
        recent_success_rate: success,
        run_dir: run_dir.display().to_string(),
        checkpoint,
    })
}

/// Restarts child processes that died while the run goes on.
fn supervise(workers: &mut [(String, Worker)], exe: &Path, shutdown: &AtomicBool) -> Result<()> {
    if shutdown.load(Ordering::SeqCst) {
        return Ok(());
    }
    for (name, w) in workers.iter_mut() {
        if let Worker::Process {
            child,
            cmd,
            log,
            restarts,
            last_start,
        } = w
            && let Ok(Some(status)) = child.try_wait()
        {
            if last_start.elapsed() < Duration::from_secs(2) {
                continue; // give a crashing role a moment before the next try
            }
            *restarts += 1;
            tracing::warn!(role = %name, %status, restarts = *restarts, log = %log.display(), "role exited; restarting it");
            let mut args = cmd.clone();
            if name.starts_with("learner") && !args.iter().any(|a| a == "--resume") {
                args.push("--resume".into());
                *cmd = args.clone();
            }
            *child = spawn_child(exe, &args, log)?;
            *last_start = Instant::now();
        }
    }
    Ok(())
}

/// Runs a role's `run` in a thread of this process (`--in-process`).
fn spawn_thread(
    cfg: &Config,
    args: &[String],
    stop: Arc<AtomicBool>,
) -> Result<std::thread::JoinHandle<()>> {
    let cfg = cfg.clone();
    let args = args.to_vec();
    let role = args.first().cloned().unwrap_or_default();
    let id: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0);
    let actors = cfg.run.actors;
    let resume = args.iter().any(|a| a == "--resume");
    Ok(std::thread::Builder::new()
        .name(role.clone())
        .spawn(move || {
            let result: Result<(), String> = match role.as_str() {
                "replay" => latentdrive_replay::service::run(&cfg, &id.to_string(), stop)
                    .map(|_| ())
                    .map_err(|e| e.to_string()),
                "learner" => {
                    latentdrive_learner::service::run(&cfg, &id.to_string(), resume, 0, stop)
                        .map(|_| ())
                        .map_err(|e| e.to_string())
                }
                _ => latentdrive_actor::service::run(&cfg, id, actors, 0, stop)
                    .map(|_| ())
                    .map_err(|e| e.to_string()),
            };
            if let Err(e) = result {
                tracing::error!(role = %role, error = %e, "role failed");
            }
        })?)
}

/// Episode return and length, success rate, ε, loss: PNGs in `<run>/plots`.
fn write_plots(run_dir: &Path, observed: &Mutex<Observed>) -> Result<()> {
    let dir = run_dir.join("plots");
    std::fs::create_dir_all(&dir)?;
    let eps: Vec<EpisodeSummary> = observed
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned"))?
        .episodes
        .clone();
    let pts = |f: &dyn Fn(&EpisodeSummary) -> f64| -> Vec<(f64, f64)> {
        eps.iter().map(|e| (e.env_steps as f64, f(e))).collect()
    };
    let ret = pts(&|e| e.ret);
    line_chart(
        &dir.join("return.png"),
        "Episode return",
        "environment steps",
        "return",
        &[
            Series::line("episode", ret.clone()),
            Series::line("mean of 50", moving_average(&ret, 50)),
        ],
    )?;
    let len = pts(&|e| e.length as f64);
    line_chart(
        &dir.join("length.png"),
        "Episode length",
        "environment steps",
        "steps",
        &[
            Series::line("episode", len.clone()),
            Series::line("mean of 50", moving_average(&len, 50)),
        ],
    )?;
    line_chart(
        &dir.join("success.png"),
        "Success rate (mean of 100 episodes)",
        "environment steps",
        "success",
        &[Series::line(
            "success",
            moving_average(&pts(&|e| e.success as u8 as f64), 100),
        )],
    )?;
    line_chart(
        &dir.join("epsilon.png"),
        "Exploration ε",
        "environment steps",
        "ε",
        &[Series::line("ε", pts(&|e| e.epsilon))],
    )?;
    // Loss from the learner's metrics CSV.
    let metrics = run_dir.join("learner").join("metrics.csv");
    if let Ok(text) = std::fs::read_to_string(&metrics) {
        let mut loss = Vec::new();
        let mut q = Vec::new();
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split(',').collect();
            if let (Some(u), Some(l), Some(mq)) = (f.get(1), f.get(3), f.get(4))
                && let (Ok(u), Ok(l), Ok(mq)) =
                    (u.parse::<f64>(), l.parse::<f64>(), mq.parse::<f64>())
            {
                loss.push((u, l));
                q.push((u, mq));
            }
        }
        line_chart(
            &dir.join("loss.png"),
            "TD loss",
            "updates",
            "loss",
            &[Series::line("loss", loss)],
        )?;
        line_chart(
            &dir.join("q.png"),
            "Mean Q(s, a) of sampled batches",
            "updates",
            "Q",
            &[Series::line("mean Q", q)],
        )?;
    }
    Ok(())
}
