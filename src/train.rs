//! `latentdrive train`: the whole system on one machine. An embedded zenoh router, the replay
//! service, the learner and K actors — as child processes (the default; each is the same
//! `latentdrive replay|learner|actor` a user would start on another host) or as threads of this
//! process (`--in-process`, the same code paths) — plus a live progress line, a run folder
//! (configuration, metrics CSVs, PNG plots, checkpoints, logs) and a supervisor that restarts
//! a role that dies.

use crate::plots::{Series, line_chart, moving_average};
use crate::roles::{RoleSpec, Worker};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use latentdrive_common::config::{Config, NetConfig, NetMode};
use latentdrive_common::keys::{Keys, Role};
use latentdrive_common::layout::RunDir;
use latentdrive_common::messages::{
    self, CsvLog, EpisodeRecord, EpisodeSummary, LearnerMetrics, read_csv_lossy,
};
use latentdrive_common::net;
use latentdrive_common::status::RoleStatus;
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Zenoh's usual port: the embedded router takes it on loopback when it is free, so that
/// `latentdrive monitor` and stock zenoh tools find the run with their defaults.
pub const USUAL_PORT: u16 = 7447;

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
    /// Child processes log at debug level (`-v`).
    pub verbose: bool,
    /// No start-up lines, no bar, no progress lines (a bench watching the run itself).
    pub quiet: bool,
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

/// The latest status of every role (by key), and every episode summary, as seen on the network.
#[derive(Default)]
struct Observed {
    status: BTreeMap<String, RoleStatus>,
    rejected: u64,
    episodes: Vec<EpisodeSummary>,
    new_episodes: Vec<EpisodeSummary>,
}

/// Runs the whole system until `cfg.run.max_steps` environment steps (all actors together)
/// or until `shutdown` is set.
pub fn train(
    mut cfg: Config,
    opts: TrainOptions,
    shutdown: Arc<AtomicBool>,
) -> Result<TrainSummary> {
    let run = RunDir::new(&cfg.run.dir);
    std::fs::create_dir_all(run.logs())
        .with_context(|| format!("creating {}", run.logs().display()))?;
    let keys = Keys::new(&cfg.run.name).context("run.name")?;
    let (session, role_net, endpoint) = network(&cfg)?;
    // The run folder keeps the configuration as given, so that `--config <run>/config.toml
    // train --resume` works again later; the roles get theirs, wired to this run's router.
    std::fs::write(run.config(), cfg.to_toml())
        .with_context(|| format!("writing {}", run.config().display()))?;
    cfg.net = role_net;
    let roles_config = run.logs().join("roles.toml");
    std::fs::write(&roles_config, cfg.to_toml())
        .with_context(|| format!("writing {}", roles_config.display()))?;
    let label = opts
        .label
        .as_deref()
        .map(|l| format!("{l} "))
        .unwrap_or_default();
    if !opts.quiet {
        announce(&cfg, &opts, &run, &endpoint, &label);
    }

    let observed = Arc::new(Mutex::new(Observed::default()));
    let _subscriptions = observe(&session, &keys, &observed)?;
    let specs = RoleSpec::of_run(&cfg, opts.resume);
    let child_stop = Arc::new(AtomicBool::new(false));
    let mut workers = specs
        .iter()
        .map(|spec| {
            let how = (opts.in_process, opts.verbose);
            Worker::start(spec, &cfg, &roles_config, &run, how, &child_stop)
        })
        .collect::<Result<Vec<_>>>()?;

    let mut view = View::new(&cfg, &opts, &run)?;
    let mut last_plot = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(250));
        let done = view.update(&observed, &keys, &label)?;
        if !shutdown.load(Ordering::SeqCst) {
            for w in &mut workers {
                w.supervise()?;
            }
        }
        if last_plot.elapsed() >= Duration::from_secs(30) {
            last_plot = Instant::now();
            if let Err(e) = write_plots(&run, &observed) {
                tracing::warn!(error = %e, "plots not written");
            }
        }
        if done || shutdown.load(Ordering::SeqCst) {
            break;
        }
    }
    view.bar.finish();
    // Stop: actors first (they flush), then the learner (final checkpoint), then the replay
    // service (final snapshot).
    child_stop.store(true, Ordering::SeqCst);
    for role in [Role::Actor, Role::Learner, Role::Replay] {
        for w in workers.iter_mut().filter(|w| w.spec.role == role) {
            w.stop();
        }
    }
    write_plots(&run, &observed)?;
    Ok(view.summary(&run))
}

/// The session `train` watches the run through and the roles' network settings: an embedded
/// router on loopback (zenoh's usual port when it is free), unless the configuration names a
/// network. Also the endpoint, for the start-up lines.
fn network(cfg: &Config) -> Result<(zenoh::Session, NetConfig, Endpoint)> {
    if !cfg.net.connect.is_empty() || cfg.net.mode == NetMode::Client {
        let endpoint = Endpoint {
            text: cfg.net.connect.join(", "),
            embedded: false,
        };
        return Ok((net::open(&cfg.net)?, cfg.net.clone(), endpoint));
    }
    // The usual port when nothing holds it (a probe first, so that a port held by, say, a
    // zenohd is passed over without zenoh's own warning), else (or if another run took it in
    // between) any free one.
    let usual_free = std::net::TcpListener::bind(("127.0.0.1", USUAL_PORT)).is_ok();
    let opened = usual_free
        .then(|| open_router(cfg, USUAL_PORT))
        .and_then(Result::ok);
    let (session, endpoint) = match opened {
        Some(found) => found,
        None => {
            let port = net::free_loopback_port().context("finding a free port")?;
            open_router(cfg, port)?
        }
    };
    let roles = local_roles(&cfg.net, &endpoint);
    let endpoint = Endpoint {
        text: endpoint,
        embedded: true,
    };
    Ok((session, roles, endpoint))
}

/// The network settings of roles that `train` runs on this machine around its router at
/// `router`: peers that join through the router and listen on a loopback port of their own, so
/// that zenoh's gossip connects them to each other directly. Their heavy traffic (a 280 kB
/// batch per update from the replay service to the learner) then goes from one process to the
/// other, not through the router's process; the router still joins them, and serves `monitor`
/// and stock zenoh tools.
pub fn local_roles(net: &NetConfig, router: &str) -> NetConfig {
    let mut roles = net.clone();
    roles.mode = NetMode::Peer;
    roles.connect = vec![router.to_string()];
    roles.listen = vec!["tcp/127.0.0.1:0".to_string()];
    roles
}

/// Where the run's network is, for the start-up lines.
struct Endpoint {
    text: String,
    /// `train`'s own router on loopback (not a network the configuration named).
    embedded: bool,
}

/// The embedded router on loopback `port`; on the usual port it also answers multicast
/// scouting, so that stock zenoh tools (which scout by default) find it.
fn open_router(cfg: &Config, port: u16) -> Result<(zenoh::Session, String)> {
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut router = cfg.net.clone();
    router.mode = NetMode::Router;
    router.listen = vec![endpoint.clone()];
    router.multicast_scouting = port == USUAL_PORT;
    Ok((net::open(&router)?, endpoint))
}

/// The start-up lines: what runs, where the run folder is, how to watch.
fn announce(cfg: &Config, opts: &TrainOptions, run: &RunDir, endpoint: &Endpoint, label: &str) {
    let actors = cfg.run.actors;
    let how = if opts.in_process {
        "threads of this process"
    } else {
        "child processes"
    };
    crate::progress!(
        "{label}training `{}`: replay service, learner and {actors} actor{} ({} envs each) as {how}, {} steps{}",
        cfg.run.name,
        if actors == 1 { "" } else { "s" },
        cfg.actor.envs,
        cfg.run.max_steps,
        if opts.resume { ", resumed" } else { "" }
    );
    crate::progress!(
        "{label}run folder {} (configuration {}, logs {})",
        run.root().display(),
        run.config().display(),
        run.logs().display()
    );
    let usual = format!("tcp/127.0.0.1:{USUAL_PORT}");
    let (connect, taken) = match endpoint {
        Endpoint { text, .. } if *text == usual => (String::new(), String::new()),
        Endpoint {
            text,
            embedded: true,
        } => (format!(" --connect {text}"), format!(" ({usual} is taken)")),
        Endpoint { text, .. } => (format!(" --connect {text}"), String::new()),
    };
    let endpoint = &endpoint.text;
    crate::progress!(
        "{label}zenoh {endpoint}{taken}; watch it with `latentdrive monitor{connect}` or any zenoh client on 'latentdrive/{}/**'",
        cfg.run.name
    );
}

/// Subscribes to every role's status and every episode summary.
fn observe(
    session: &zenoh::Session,
    keys: &Keys,
    observed: &Arc<Mutex<Observed>>,
) -> Result<Vec<zenoh::pubsub::Subscriber<()>>> {
    let obs = observed.clone();
    let status = session
        .declare_subscriber(keys.status_all())
        .callback(move |s| {
            let Ok(mut o) = obs.lock() else { return };
            match RoleStatus::parse(&s.payload().to_bytes()) {
                Ok(status) => {
                    o.status.insert(s.key_expr().as_str().to_string(), status);
                }
                Err(e) => {
                    o.rejected += 1;
                    tracing::warn!(key = %s.key_expr(), error = %e, "rejected a status message");
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let obs = observed.clone();
    let episodes = session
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
    Ok(vec![status, episodes])
}

/// The progress bar (or a line every 10 s without a terminal), `episodes.csv`, and the counts
/// the summary reports.
struct View {
    bar: ProgressBar,
    tty: bool,
    quiet: bool,
    csv: CsvLog<EpisodeRecord>,
    max_steps: u64,
    started: Instant,
    last_line: Instant,
    recent: VecDeque<bool>,
    env_steps: u64,
    updates: u64,
    episodes: u64,
}

impl View {
    fn new(cfg: &Config, opts: &TrainOptions, run: &RunDir) -> Result<View> {
        let bar = if opts.label.is_some() || opts.quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(cfg.run.max_steps.max(1))
        };
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        // A resumed run continues its learning curve; a fresh one (even in a folder an earlier,
        // unfinished attempt left behind) starts a new one.
        let csv = CsvLog::open(&run.episodes(), opts.resume)
            .with_context(|| format!("opening {}", run.episodes().display()))?;
        Ok(View {
            bar,
            tty: opts.label.is_none() && std::io::IsTerminal::is_terminal(&std::io::stderr()),
            quiet: opts.quiet,
            csv,
            max_steps: cfg.run.max_steps,
            started: Instant::now(),
            last_line: Instant::now(),
            recent: VecDeque::new(),
            env_steps: 0,
            updates: 0,
            episodes: 0,
        })
    }

    /// The environment steps the line shows: at most the run's budget (0: no budget).
    fn shown_steps(&self) -> u64 {
        if self.max_steps > 0 {
            self.env_steps.min(self.max_steps)
        } else {
            self.env_steps
        }
    }

    fn success(&self) -> f64 {
        self.recent.iter().filter(|s| **s).count() as f64 / self.recent.len().max(1) as f64
    }

    /// Takes what arrived: new episodes into the CSV, the roles' statuses into the line.
    /// Returns whether the run has its steps.
    fn update(&mut self, observed: &Mutex<Observed>, keys: &Keys, label: &str) -> Result<bool> {
        let line = {
            let mut o = observed
                .lock()
                .map_err(|_| anyhow::anyhow!("monitor state poisoned"))?;
            let fresh = std::mem::take(&mut o.new_episodes);
            for e in &fresh {
                self.csv.push(&e.record.rounded())?;
                self.recent.push_back(e.record.success);
                if self.recent.len() > 100 {
                    self.recent.pop_front();
                }
            }
            self.episodes += fresh.len() as u64;
            o.episodes.extend(fresh);
            self.line(&o.status, keys)
        };
        // The actors' last batches may pass the budget by a few steps: the line counts up to
        // it, and the summary reports the exact count.
        let shown = self.shown_steps();
        self.bar.set_position(shown);
        if !self.tty && !self.quiet && self.last_line.elapsed() >= Duration::from_secs(10) {
            self.last_line = Instant::now();
            crate::progress!(
                "{label}[{:>5.0} s] {shown}/{} steps {line}",
                self.started.elapsed().as_secs_f64(),
                self.max_steps
            );
        }
        self.bar.set_message(line);
        Ok(self.max_steps > 0 && self.env_steps >= self.max_steps)
    }

    /// `| 12 episodes | ε 0.850 | success 0% | 160 steps/s | 900 updates (150/s) | loss 0.0123`.
    fn line(&mut self, status: &BTreeMap<String, RoleStatus>, keys: &Keys) -> String {
        let mine = status
            .iter()
            .filter(|(k, _)| keys.parse_role_key(k).is_some())
            .map(|(_, s)| s);
        let (mut ups, mut loss, mut eps, mut sps) = (0.0, 0.0, Vec::new(), 0.0);
        for s in mine {
            match s {
                RoleStatus::Replay(r) => self.env_steps = r.env_steps,
                RoleStatus::Learner(l) => {
                    (self.updates, ups, loss) = (l.updates, l.updates_per_sec, l.loss);
                }
                RoleStatus::Actor(a) => {
                    eps.push(a.epsilon);
                    sps += a.steps_per_sec;
                }
            }
        }
        format!(
            "| {} episodes | ε {} | success {:.0}% | {sps:.0} steps/s | {} updates ({ups:.0}/s) | loss {loss:.4}",
            self.episodes,
            epsilon_shown(&eps),
            self.success() * 100.0,
            self.updates
        )
    }

    fn summary(&self, run: &RunDir) -> TrainSummary {
        let checkpoint = latentdrive_policy::folder::checkpoints(run)
            .pop()
            .map(|p| p.display().to_string());
        TrainSummary {
            env_steps: self.env_steps,
            episodes: self.episodes,
            updates: self.updates,
            seconds: self.started.elapsed().as_secs_f64(),
            recent_success_rate: self.success(),
            run_dir: run.root().display().to_string(),
            checkpoint,
        }
    }
}

/// The actors' mean ε to three decimals, `–` before any actor has reported (an empty sum of
/// floats is −0.0, which printed as `-0.000`).
fn epsilon_shown(eps: &[f64]) -> String {
    if eps.is_empty() {
        return "–".to_string();
    }
    format!("{:.3}", eps.iter().sum::<f64>() / eps.len() as f64)
}

/// Episode return and length, success rate, ε, loss: PNGs in `<run>/plots`.
fn write_plots(run: &RunDir, observed: &Mutex<Observed>) -> Result<()> {
    let dir = run.plots();
    std::fs::create_dir_all(&dir)?;
    let eps: Vec<EpisodeSummary> = observed
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned"))?
        .episodes
        .clone();
    let pts = |f: &dyn Fn(&EpisodeRecord) -> f64| -> Vec<(f64, f64)> {
        eps.iter()
            .map(|e| (e.record.env_steps as f64, f(&e.record)))
            .collect()
    };
    for (file, title, axis, points) in [
        ("return.png", "Episode return", "return", pts(&|e| e.ret)),
        (
            "length.png",
            "Episode length",
            "steps",
            pts(&|e| e.length as f64),
        ),
    ] {
        let series = [
            Series::line("episode", points.clone()),
            Series::line("mean of 50", moving_average(&points, 50)),
        ];
        line_chart(&dir.join(file), title, "environment steps", axis, &series)?;
    }
    let success = moving_average(&pts(&|e| e.success as u8 as f64), 100);
    line_chart(
        &dir.join("success.png"),
        "Success rate (mean of 100 episodes)",
        "environment steps",
        "success",
        &[Series::line("success", success)],
    )?;
    line_chart(
        &dir.join("epsilon.png"),
        "Exploration ε",
        "environment steps",
        "ε",
        &[Series::line("ε", pts(&|e| e.epsilon))],
    )?;
    // Loss and Q from the learner's metrics.
    let Ok(text) = std::fs::read_to_string(run.learner_metrics()) else {
        return Ok(());
    };
    let (rows, _) = read_csv_lossy::<LearnerMetrics>(&text);
    let by_update = |f: &dyn Fn(&LearnerMetrics) -> f64| -> Vec<(f64, f64)> {
        rows.iter().map(|m| (m.updates as f64, f(m))).collect()
    };
    line_chart(
        &dir.join("loss.png"),
        "TD loss",
        "updates",
        "loss",
        &[Series::line("loss", by_update(&|m| m.loss))],
    )?;
    line_chart(
        &dir.join("q.png"),
        "Mean Q(s, a) of sampled batches",
        "updates",
        "Q",
        &[Series::line("mean Q", by_update(&|m| m.mean_q))],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epsilon_reads_as_a_dash_until_an_actor_reports() {
        assert_eq!(epsilon_shown(&[]), "–");
        assert_eq!(epsilon_shown(&[0.5, 0.25]), "0.375");
    }
}
