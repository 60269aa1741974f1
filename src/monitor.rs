//! `latentdrive monitor`: a live table of a run, from the roles' JSON status messages,
//! liveliness tokens and episode summaries — nothing a stock zenoh tool could not read too.

use anyhow::Result;
use latentdrive_common::config::Config;
use latentdrive_common::keys::Keys;
use latentdrive_common::messages::{self, EpisodeSummary};
use latentdrive_common::net;
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// What the monitor has seen.
#[derive(Default)]
pub struct View {
    pub status: BTreeMap<String, serde_json::Value>,
    pub alive: BTreeSet<String>,
    pub recent: VecDeque<bool>,
}

fn f(v: &serde_json::Value, k: &str) -> f64 {
    v.get(k).and_then(|x| x.as_f64()).unwrap_or(0.0)
}

/// The table, as text.
pub fn render(keys: &Keys, view: &View) -> String {
    let mut out = String::new();
    let role_of = |k: &str| {
        keys.parse_role_key(k)
            .map(|(r, i)| (r.to_string(), i.to_string()))
    };
    let alive_actors: Vec<String> = view
        .alive
        .iter()
        .filter_map(|k| role_of(k))
        .filter(|(r, _)| r == "actor")
        .map(|(_, i)| i)
        .collect();
    out.push_str(&format!(
        "run {}   actors alive: {}\n\n",
        keys.prefix(),
        alive_actors.len()
    ));
    out.push_str(&format!(
        "{:<12} {:>10} {:>10} {:>8} {:>8} {:>9} {:>8}\n",
        "actor", "steps/s", "steps", "ε", "version", "success", "outbox"
    ));
    let mut total = 0.0;
    for (k, v) in &view.status {
        if let Some((r, id)) = role_of(k)
            && r == "actor"
        {
            let gone = if alive_actors.contains(&id) {
                ""
            } else {
                " (gone)"
            };
            total += if gone.is_empty() {
                f(v, "steps_per_sec")
            } else {
                0.0
            };
            out.push_str(&format!(
                "{:<12} {:>10.0} {:>10.0} {:>8.3} {:>8.0} {:>8.0}% {:>8.0}{gone}\n",
                id,
                f(v, "steps_per_sec"),
                f(v, "env_steps"),
                f(v, "epsilon"),
                f(v, "policy_version"),
                f(v, "recent_success_rate") * 100.0,
                f(v, "outbox_batches")
            ));
        }
    }
    out.push_str(&format!("{:<12} {:>10.0}\n\n", "total", total));
    for (k, v) in &view.status {
        match role_of(k).map(|(r, _)| r).as_deref() {
            Some("replay") => {
                let gaps: f64 = v["actors"].as_object().map_or(0.0, |a| a.values().map(|x| f(x, "gaps")).sum());
                out.push_str(&format!(
                    "replay   size {:>5.0}/{:<5.0} ingest {:>7.0}/s  samples {:>8.0}/s  accepted {:>9.0}  gaps {:.0}  rejected {:.0}  pending {:.0}\n",
                    f(&v["table"], "size"),
                    f(&v["table"], "capacity"),
                    f(v, "inserts_per_sec"),
                    f(v, "samples_per_sec"),
                    f(v, "env_steps"),
                    gaps,
                    f(&v["rejected"], "rejected"),
                    f(v, "pending_batches")
                ));
            }
            Some("learner") => out.push_str(&format!(
                "learner  updates {:>9.0} ({:>5.0}/s)  loss {:>9.4}  mean Q {:>8.2}  max Q {:>8.2}  policy lag {:>6.2}  version {:.0}{}\n",
                f(v, "updates"),
                f(v, "updates_per_sec"),
                f(v, "loss"),
                f(v, "mean_q"),
                f(v, "max_q"),
                f(v, "policy_lag"),
                f(v, "weights_version"),
                if v["q_diverged"].as_bool() == Some(true) {
                    format!("  DIVERGED: max Q above the return bound {:.0}", f(v, "q_bound"))
                } else {
                    String::new()
                }
            )),
            _ => {}
        }
    }
    let n = view.recent.len();
    let s = view.recent.iter().filter(|x| **x).count();
    out.push_str(&format!(
        "\nrecent episodes: {n}, success {:.0}%\n",
        if n > 0 {
            100.0 * s as f64 / n as f64
        } else {
            0.0
        }
    ));
    out
}

/// Shows the live table until `shutdown` (or, with `once`, prints it once after `wait`).
pub fn run(cfg: &Config, once: Option<Duration>, shutdown: Arc<AtomicBool>) -> Result<()> {
    let keys = Keys::new(&cfg.run.name).ok_or_else(|| anyhow::anyhow!("invalid run name"))?;
    let session = net::open(&cfg.net)?;
    let view = Arc::new(Mutex::new(View::default()));
    let v1 = view.clone();
    let _status = session
        .declare_subscriber(keys.status_all())
        .callback(move |s| {
            if let Ok(j) = serde_json::from_slice(&s.payload().to_bytes())
                && let Ok(mut v) = v1.lock()
            {
                v.status.insert(s.key_expr().as_str().to_string(), j);
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let v2 = view.clone();
    let _alive = session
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
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let v3 = view.clone();
    let _eps = session
        .declare_subscriber(keys.episodes_all())
        .callback(move |s| {
            if let Ok(e) = messages::parse::<EpisodeSummary>(&s.payload().to_bytes())
                && let Ok(mut v) = v3.lock()
            {
                v.recent.push_back(e.success);
                if v.recent.len() > 100 {
                    v.recent.pop_front();
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    // The latest status of every role at once, without waiting for the next publication.
    if let Ok(replies) = session
        .get(keys.status_all())
        .timeout(Duration::from_secs(2))
        .wait()
    {
        while let Ok(Some(r)) = replies.recv_timeout(Duration::from_secs(2)) {
            if let Ok(s) = r.result()
                && let Ok(j) = serde_json::from_slice(&s.payload().to_bytes())
                && let Ok(mut v) = view.lock()
            {
                v.status.insert(s.key_expr().as_str().to_string(), j);
            }
        }
    }
    let started = Instant::now();
    loop {
        if let Some(wait) = once {
            if started.elapsed() >= wait {
                let table = render(
                    &keys,
                    &*view.lock().map_err(|_| anyhow::anyhow!("poisoned"))?,
                );
                crate::outln!("{table}")?;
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
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::keys::Role;

    fn learner_line(status: serde_json::Value) -> String {
        let keys = Keys::new("t").expect("valid run name");
        let mut view = View::default();
        view.status.insert(keys.status(Role::Learner, "0"), status);
        let table = render(&keys, &view);
        table
            .lines()
            .find(|l| l.starts_with("learner"))
            .unwrap_or_else(|| panic!("no learner line in\n{table}"))
            .to_string()
    }

    #[test]
    fn a_learner_above_its_q_bound_is_flagged_and_one_under_it_is_not() {
        let healthy = learner_line(serde_json::json!({
            "updates": 100_000, "max_q": 770.0, "q_bound": 1000.0, "q_diverged": false
        }));
        assert!(healthy.contains("max Q   770.00"), "{healthy}");
        assert!(!healthy.contains("DIVERGED"), "{healthy}");
        let diverged = learner_line(serde_json::json!({
            "updates": 113_000, "max_q": 9400.0, "q_bound": 1000.0, "q_diverged": true
        }));
        assert!(
            diverged.ends_with("DIVERGED: max Q above the return bound 1000"),
            "{diverged}"
        );
        // A learner older than the flag shows as before.
        let old = learner_line(serde_json::json!({ "updates": 5, "max_q": 1.0 }));
        assert!(!old.contains("DIVERGED"), "{old}");
    }
}
