//! `latentdrive monitor`: a live table of a run, from the roles' JSON status messages,
//! liveliness tokens and episode summaries — nothing a stock zenoh tool could not read too.

use anyhow::{Context, Result};
use latentdrive_common::config::{Config, NetConfig};
use latentdrive_common::keys::Keys;
use latentdrive_common::messages::{self, EpisodeSummary};
use latentdrive_common::net;
use latentdrive_common::status::{ActorStatus, LearnerStatus, ReplayStatus, RoleStatus};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// What the monitor has seen.
#[derive(Default)]
pub struct View {
    /// The latest status on each key.
    pub status: BTreeMap<String, RoleStatus>,
    /// Status messages that did not read (another version, damaged) or whose role is not
    /// their key's (`status/<role>/<id>`).
    pub rejected: u64,
    /// Episode summaries that did not read.
    pub rejected_episodes: u64,
    pub alive: BTreeSet<String>,
    pub recent: VecDeque<bool>,
}

impl View {
    /// Takes a status message published on `key`.
    pub fn take(&mut self, key: &str, bytes: &[u8]) {
        let key_role = key.rsplit('/').nth(1).unwrap_or_default();
        match RoleStatus::parse(bytes) {
            Ok(s) if s.role().name() == key_role => {
                self.status.insert(key.to_string(), s);
            }
            Ok(s) => {
                self.rejected += 1;
                tracing::debug!(
                    key,
                    role = s.role().name(),
                    "rejected a status on another role's key"
                );
            }
            Err(e) => {
                self.rejected += 1;
                tracing::debug!(key, error = %e, "rejected a status message");
            }
        }
    }

    /// Takes an episode summary.
    pub fn take_episode(&mut self, bytes: &[u8]) {
        match messages::parse::<EpisodeSummary>(bytes) {
            Ok(e) => {
                self.recent.push_back(e.record.success);
                if self.recent.len() > 100 {
                    self.recent.pop_front();
                }
            }
            Err(e) => {
                self.rejected_episodes += 1;
                tracing::debug!(error = %e, "rejected an episode summary");
            }
        }
    }
}

/// What the monitor sees, as JSON (`monitor --once-after S --json`): for scripts and tests.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Snapshot {
    pub run: String,
    /// Ids of the actors whose liveliness tokens are up.
    pub actors_alive: Vec<String>,
    pub actors: Vec<ActorStatus>,
    pub replay: Vec<ReplayStatus>,
    pub learner: Vec<LearnerStatus>,
    pub recent_episodes: usize,
    pub recent_success_rate: f64,
    /// Status messages that did not read, or not as their key's role.
    pub rejected: u64,
    /// Episode summaries that did not read.
    #[serde(default)]
    pub rejected_episodes: u64,
}

/// The view of `keys`' run as a [`Snapshot`].
pub fn snapshot(keys: &Keys, view: &View) -> Snapshot {
    let mut snap = Snapshot {
        run: keys.prefix().to_string(),
        actors_alive: view
            .alive
            .iter()
            .filter_map(|k| keys.parse_role_key(k))
            .filter(|(r, _)| *r == "actor")
            .map(|(_, i)| i.to_string())
            .collect(),
        actors: Vec::new(),
        replay: Vec::new(),
        learner: Vec::new(),
        recent_episodes: view.recent.len(),
        recent_success_rate: view.recent.iter().filter(|x| **x).count() as f64
            / view.recent.len().max(1) as f64,
        rejected: view.rejected,
        rejected_episodes: view.rejected_episodes,
    };
    for (k, s) in &view.status {
        if keys.parse_role_key(k).is_none() {
            continue;
        }
        match s {
            RoleStatus::Actor(a) => snap.actors.push(a.clone()),
            RoleStatus::Replay(r) => snap.replay.push(r.clone()),
            RoleStatus::Learner(l) => snap.learner.push(l.clone()),
        }
    }
    snap
}

/// The table, as text.
pub fn render(keys: &Keys, view: &View) -> String {
    let alive_actors: Vec<&str> = view
        .alive
        .iter()
        .filter_map(|k| keys.parse_role_key(k))
        .filter(|(r, _)| *r == "actor")
        .map(|(_, i)| i)
        .collect();
    let mut out = format!(
        "run {}   actors alive: {}\n\n",
        keys.prefix(),
        alive_actors.len()
    );
    out.push_str(&format!(
        "{:<12} {:>10} {:>10} {:>8} {:>8} {:>9} {:>8}\n",
        "actor", "steps/s", "steps", "ε", "version", "success", "outbox"
    ));
    let mut total = 0.0;
    for (k, s) in &view.status {
        if let (Some((_, id)), RoleStatus::Actor(a)) = (keys.parse_role_key(k), s) {
            let alive = alive_actors.contains(&id);
            if alive {
                total += a.steps_per_sec;
            }
            out.push_str(&actor_line(id, a, alive));
        }
    }
    out.push_str(&format!("{:<12} {:>10.0}\n\n", "total", total));
    for (k, s) in &view.status {
        match (keys.parse_role_key(k), s) {
            (Some(_), RoleStatus::Replay(r)) => out.push_str(&replay_line(r)),
            (Some(_), RoleStatus::Learner(l)) => out.push_str(&learner_line(l)),
            _ => {}
        }
    }
    let n = view.recent.len();
    let ok = view.recent.iter().filter(|x| **x).count();
    out.push_str(&format!(
        "\nrecent episodes: {n}, success {:.0}%\n",
        100.0 * ok as f64 / n.max(1) as f64
    ));
    if view.rejected > 0 || view.rejected_episodes > 0 {
        out.push_str(&format!(
            "not read: {} status messages, {} episode summaries (another version?)\n",
            view.rejected, view.rejected_episodes
        ));
    }
    out
}

fn actor_line(id: &str, a: &ActorStatus, alive: bool) -> String {
    format!(
        "{:<12} {:>10.0} {:>10} {:>8.3} {:>8} {:>8.0}% {:>8}{}\n",
        id,
        a.steps_per_sec,
        a.env_steps,
        a.epsilon,
        a.policy_version,
        a.recent_success_rate * 100.0,
        a.outbox_batches,
        if alive { "" } else { " (gone)" }
    )
}

fn replay_line(r: &ReplayStatus) -> String {
    format!(
        "replay   size {:>5}/{:<5} ingest {:>7.0}/s  samples {:>8.0}/s  accepted {:>9}  gaps {}  rejected {}  pending {}\n",
        r.table.size,
        r.table.capacity,
        r.inserts_per_sec,
        r.samples_per_sec,
        r.env_steps,
        r.gaps(),
        r.rejected.rejected,
        r.pending_batches
    )
}

fn learner_line(l: &LearnerStatus) -> String {
    let diverged = if l.q_diverged {
        format!("  DIVERGED: max Q above the return bound {:.0}", l.q_bound)
    } else {
        String::new()
    };
    format!(
        "learner  updates {:>9} ({:>5.0}/s)  loss {:>9.4}  mean Q {:>8.2}  max Q {:>8.2}  policy lag {:>6.2}  version {}{diverged}\n",
        l.updates, l.updates_per_sec, l.loss, l.mean_q, l.max_q, l.policy_lag, l.weights_version
    )
}

/// How long a `--once-after` monitor waits for its router and its run: the wait itself, but
/// never less than a second.
const MIN_FIND: Duration = Duration::from_secs(1);

/// What the runs live on a network leave to choose: the one run, none yet (`Ok(None)`), or an
/// error listing several.
pub fn choose_run(runs: &BTreeSet<String>, endpoints: &str) -> Result<Option<String>> {
    let mut it = runs.iter();
    match (it.next(), it.next()) {
        (None, _) => Ok(None),
        (Some(one), None) => Ok(Some(one.clone())),
        _ => anyhow::bail!(
            "{} runs are live on {endpoints}: {}; pick one with --run NAME",
            runs.len(),
            runs.iter().cloned().collect::<Vec<_>>().join(", ")
        ),
    }
}

/// The run to show when none is named: the one run whose roles hold liveliness tokens on the
/// network. Without `deadline` it waits for one until `stop`; several are an error that lists
/// them.
pub fn find_run(
    session: &zenoh::Session,
    net: &NetConfig,
    deadline: Option<Instant>,
    stop: &AtomicBool,
) -> Result<String> {
    let (_, endpoints) = net::waits_for(net);
    let started = Instant::now();
    let mut said = false;
    loop {
        let left = deadline.map_or(Duration::from_secs(1), |d| {
            d.saturating_duration_since(Instant::now())
        });
        let runs = net::live_runs(
            session,
            left.clamp(Duration::from_millis(500), Duration::from_secs(1)),
        )
        .context("asking which runs are live")?;
        if let Some(run) = choose_run(&runs, &endpoints)? {
            tracing::info!(run, "the one run live on {endpoints}");
            return Ok(run);
        }
        let waited = started.elapsed().as_secs_f64();
        if stop.load(Ordering::SeqCst) {
            anyhow::bail!("stopped after {waited:.0} s: no run is live on {endpoints} yet");
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            anyhow::bail!(
                "no run is live on {endpoints} (no role holds a token under {}) within {waited:.0} s; \
                 start one, or name it with --run NAME",
                latentdrive_common::keys::alive_any_run()
            );
        }
        if !said && deadline.is_none() {
            eprintln!(
                "no run is live on {endpoints} yet; waiting for one (or name it with --run NAME)"
            );
            said = true;
        }
        sleep_unless(Duration::from_millis(500), stop);
    }
}

/// Sleeps `d`, or less once `stop` is set.
fn sleep_unless(d: Duration, stop: &AtomicBool) {
    let until = Instant::now() + d;
    while !stop.load(Ordering::SeqCst) && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(20).min(until - Instant::now()));
    }
}

/// Shows the live table until `shutdown` (or, with `once`, prints it once after `wait`: the
/// table, or with `json` a [`Snapshot`]). The run is `cfg.run.name` when `named` (`--run`, a
/// configuration), else the one live on the network ([`find_run`]). With `once` the router
/// and the run must answer within `wait` (at least a second); without it they are waited for
/// until `shutdown`.
pub fn run(
    cfg: &Config,
    named: bool,
    once: Option<Duration>,
    json: bool,
    shutdown: Arc<AtomicBool>,
) -> Result<()> {
    let find = once.map(|w| w.max(MIN_FIND));
    let deadline = find.map(|f| Instant::now() + f);
    let session = net::open_until(&cfg.net, find, &shutdown)?;
    let run_name = if named {
        cfg.run.name.clone()
    } else {
        find_run(&session, &cfg.net, deadline, &shutdown)?
    };
    let keys =
        Keys::new(&run_name).ok_or_else(|| anyhow::anyhow!("invalid run name `{run_name}`"))?;
    let view = Arc::new(Mutex::new(View::default()));
    let _subscribers = subscribe(&session, &keys, &view)?;
    // The latest status of every role at once, without waiting for the next publication.
    if let Ok(replies) = session
        .get(keys.status_all())
        .timeout(Duration::from_secs(2))
        .wait()
    {
        let until = Instant::now() + Duration::from_millis(2500);
        while !shutdown.load(Ordering::SeqCst) && Instant::now() < until {
            match replies.recv_timeout(Duration::from_millis(100)) {
                Ok(Some(r)) => {
                    if let Ok(s) = r.result()
                        && let Ok(mut v) = view.lock()
                    {
                        v.take(s.key_expr().as_str(), &s.payload().to_bytes());
                    }
                }
                Ok(None) => {}
                Err(_) => break,
            }
        }
    }
    let started = Instant::now();
    loop {
        if let Some(wait) = once {
            if started.elapsed() >= wait {
                let view = view.lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
                if json {
                    crate::outln!("{}", serde_json::to_string(&snapshot(&keys, &view))?)?;
                } else {
                    crate::outln!("{}", render(&keys, &view))?;
                }
                return Ok(());
            }
        } else {
            let table = render(
                &keys,
                &*view.lock().map_err(|_| anyhow::anyhow!("poisoned"))?,
            );
            // Clear the screen and draw the table at the top.
            crate::outln!("\x1b[2J\x1b[H{table}")?;
        }
        if shutdown.load(Ordering::SeqCst) {
            anyhow::ensure!(
                once.is_none(),
                "stopped before the snapshot of {}",
                keys.prefix()
            );
            return Ok(());
        }
        sleep_unless(Duration::from_millis(500), &shutdown);
    }
}

/// What the monitor holds on the network while it runs.
struct Subscribers {
    _status: zenoh::pubsub::Subscriber<()>,
    _alive: zenoh::pubsub::Subscriber<()>,
    _episodes: zenoh::pubsub::Subscriber<()>,
}

/// Subscribes `view` to the run's status messages, liveliness tokens and episodes.
fn subscribe(
    session: &zenoh::Session,
    keys: &Keys,
    view: &Arc<Mutex<View>>,
) -> Result<Subscribers> {
    let v1 = view.clone();
    let status = session
        .declare_subscriber(keys.status_all())
        .callback(move |s| {
            if let Ok(mut v) = v1.lock() {
                v.take(s.key_expr().as_str(), &s.payload().to_bytes());
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {}: {e}", keys.status_all()))?;
    let v2 = view.clone();
    let alive = session
        .liveliness()
        .declare_subscriber(keys.alive_all(None))
        .history(true)
        .callback(move |s| {
            if let Ok(mut v) = v2.lock() {
                let k = s.key_expr().as_str().to_string();
                match s.kind() {
                    zenoh::sample::SampleKind::Put => v.alive.insert(k),
                    zenoh::sample::SampleKind::Delete => v.alive.remove(&k),
                };
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {}: {e}", keys.alive_all(None)))?;
    let v3 = view.clone();
    let episodes = session
        .declare_subscriber(keys.episodes_all())
        .callback(move |s| {
            if let Ok(mut v) = v3.lock() {
                v.take_episode(&s.payload().to_bytes());
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {}: {e}", keys.episodes_all()))?;
    Ok(Subscribers {
        _status: status,
        _alive: alive,
        _episodes: episodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::keys::Role;

    fn learner_row(status: &LearnerStatus) -> String {
        let keys = Keys::new("t").expect("valid run name");
        let mut view = View::default();
        view.take(
            &keys.status(Role::Learner, "0"),
            &serde_json::to_vec(status).unwrap(),
        );
        let table = render(&keys, &view);
        table
            .lines()
            .find(|l| l.starts_with("learner"))
            .unwrap_or_else(|| panic!("no learner line in\n{table}"))
            .to_string()
    }

    #[test]
    fn a_learner_above_its_q_bound_is_flagged_and_one_under_it_is_not() {
        let mut status = LearnerStatus::new("0");
        (status.updates, status.max_q, status.q_bound) = (100_000, 770.0, 1000.0);
        let healthy = learner_row(&status);
        assert!(healthy.contains("max Q   770.00"), "{healthy}");
        assert!(!healthy.contains("DIVERGED"), "{healthy}");
        (status.updates, status.max_q, status.q_diverged) = (113_000, 9400.0, true);
        let diverged = learner_row(&status);
        assert!(
            diverged.ends_with("DIVERGED: max Q above the return bound 1000"),
            "{diverged}"
        );
    }

    #[test]
    fn a_status_of_another_version_is_counted_not_shown() {
        let keys = Keys::new("t").expect("valid run name");
        let mut view = View::default();
        let key = keys.status(Role::Learner, "0");
        view.take(&key, br#"{"v": 0, "role": "learner", "updates": 5}"#);
        view.take(&key, b"not json");
        // A learner's status on the replay service's key is not the replay service's.
        let learner = serde_json::to_vec(&LearnerStatus::new("0")).unwrap();
        view.take(&keys.status(Role::Replay, "0"), &learner);
        view.take_episode(b"not an episode");
        assert!(view.status.is_empty());
        assert_eq!((view.rejected, view.rejected_episodes), (3, 1));
        let table = render(&keys, &view);
        assert!(
            table.contains("not read: 3 status messages, 1 episode summaries"),
            "{table}"
        );
        // The same learner status on its own key is shown.
        view.take(&key, &learner);
        assert_eq!(view.status.len(), 1);
        assert_eq!(view.rejected, 3);
    }

    #[test]
    fn the_one_live_run_is_chosen_and_several_are_listed() {
        let runs = |names: &[&str]| names.iter().map(|n| n.to_string()).collect::<BTreeSet<_>>();
        let at = "tcp/127.0.0.1:7447";
        assert_eq!(choose_run(&runs(&[]), at).unwrap(), None);
        assert_eq!(
            choose_run(&runs(&["general"]), at).unwrap().as_deref(),
            Some("general")
        );
        let e = choose_run(&runs(&["general", "best"]), at)
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "2 runs are live on tcp/127.0.0.1:7447: best, general; pick one with --run NAME"
        );
    }
}
