//! The distributed loop as separate processes on loopback: a zenoh router in this test
//! process, the replay service, the learner and two actors as `latentdrive` child processes.
//! Every wait has a deadline; every child is killed when the test ends, pass or fail.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Children that are killed when dropped.
struct Procs(Vec<(String, Child)>);

impl Drop for Procs {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Procs {
    fn spawn(&mut self, name: &str, config: &Path, args: &[&str], log: &Path) {
        let out = std::fs::File::create(log.join(format!("{name}.log"))).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_latentdrive"))
            .arg("--config")
            .arg(config)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap();
        self.0.push((name.to_string(), child));
    }

    fn get(&mut self, name: &str) -> &mut Child {
        &mut self.0.iter_mut().find(|(n, _)| n == name).unwrap().1
    }

    fn terminate(&mut self, name: &str, patience: Duration) {
        let child = self.get(name);
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(child.id().to_string())
            .status();
        let deadline = Instant::now() + patience;
        while Instant::now() < deadline {
            if child.try_wait().unwrap().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!("{name} did not stop within {patience:?} of SIGTERM");
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

type Statuses = Arc<Mutex<BTreeMap<String, serde_json::Value>>>;

fn wait_for(what: &str, timeout: Duration, logs: &Path, mut cond: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if cond() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut tails = String::new();
    for entry in std::fs::read_dir(logs).unwrap().flatten() {
        let text = std::fs::read_to_string(entry.path()).unwrap_or_default();
        let tail: String = text
            .lines()
            .rev()
            .take(8)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join("\n");
        tails.push_str(&format!("--- {}\n{tail}\n", entry.path().display()));
    }
    panic!("timed out waiting for {what}\n{tails}");
}

fn status(s: &Statuses, key: &str) -> Option<serde_json::Value> {
    s.lock().unwrap().get(key).cloned()
}

#[test]
fn replay_learner_and_two_actors_as_processes() {
    let dir = std::env::temp_dir().join(format!("latentdrive-system-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let run = format!("sys{}", std::process::id());
    let encoder = repo_root().join("models/encoder-default");
    let config = dir.join("config.toml");
    std::fs::write(
        &config,
        format!(
            r#"
[run]
name = "{run}"
dir = "{}"
[net]
mode = "client"
connect = ["{endpoint}"]
lease_ms = 2000
[actor]
envs = 2
publish_batch = 16
encoder = "{}"
[replay]
capacity = 1000
min_size = 200
samples_per_insert = 0.0
snapshot_every_s = 2.0
[learner]
batch_size = 64
checkpoint_every = 1000
"#,
            dir.display(),
            encoder.display()
        ),
    )
    .unwrap();

    // The router (and observer) lives in the test process.
    let mut router_cfg = zenoh::Config::default();
    router_cfg.insert_json5("mode", r#""router""#).unwrap();
    router_cfg
        .insert_json5("listen/endpoints", &format!(r#"["{endpoint}"]"#))
        .unwrap();
    router_cfg
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    let session = zenoh::open(router_cfg).wait().unwrap();
    let statuses: Statuses = Arc::default();
    let s2 = statuses.clone();
    let prefix = format!("latentdrive/{run}/");
    let _sub = session
        .declare_subscriber(format!("latentdrive/{run}/status/**"))
        .callback(move |s| {
            if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&s.payload().to_bytes()) {
                let k = s
                    .key_expr()
                    .as_str()
                    .trim_start_matches(&prefix)
                    .to_string();
                s2.lock().unwrap().insert(k, v);
            }
        })
        .wait()
        .unwrap();

    let mut procs = Procs(Vec::new());
    procs.spawn("replay", &config, &["replay"], &logs);
    procs.spawn("learner", &config, &["learner"], &logs);
    procs.spawn(
        "actor0",
        &config,
        &["actor", "--id", "0", "--actors", "2"],
        &logs,
    );
    procs.spawn(
        "actor1",
        &config,
        &["actor", "--id", "1", "--actors", "2"],
        &logs,
    );

    // The learner updates and broadcasts: versions advance exactly every 256 updates.
    wait_for(
        "the learner to pass 600 updates",
        Duration::from_secs(150),
        &logs,
        || {
            status(&statuses, "status/learner/0")
                .is_some_and(|l| l["updates"].as_u64().unwrap_or(0) > 600)
        },
    );
    let l = status(&statuses, "status/learner/0").unwrap();
    let (updates, version) = (
        l["updates"].as_u64().unwrap(),
        l["weights_version"].as_u64().unwrap(),
    );
    assert_eq!(
        version,
        updates / 256,
        "version {version} at {updates} updates"
    );

    // Actors act with the new weights: the versions in their transitions rise.
    wait_for(
        "both actors' transitions to carry weights version ≥ 1",
        Duration::from_secs(60),
        &logs,
        || {
            status(&statuses, "status/replay/0").is_some_and(|r| {
                (0..2).all(|a| {
                    r["actors"][a.to_string()]["max_policy_version"]
                        .as_u64()
                        .unwrap_or(0)
                        >= 1
                })
            })
        },
    );

    // Kill one actor: the other and the learner go on, and its liveliness token goes away.
    let before = status(&statuses, "status/actor/1").unwrap()["env_steps"]
        .as_u64()
        .unwrap();
    let updates_before = status(&statuses, "status/learner/0").unwrap()["updates"]
        .as_u64()
        .unwrap();
    procs.get("actor0").kill().unwrap();
    let _ = procs.get("actor0").wait();
    wait_for(
        "actor 0's liveliness token to disappear",
        Duration::from_secs(15),
        &logs,
        || {
            let replies = session
                .liveliness()
                .get(format!("latentdrive/{run}/alive/actor/*"))
                .timeout(Duration::from_secs(2))
                .wait()
                .unwrap();
            let mut n = 0;
            while let Ok(Some(r)) = replies.recv_timeout(Duration::from_secs(2)) {
                if r.result().is_ok() {
                    n += 1;
                }
            }
            n == 1
        },
    );
    wait_for(
        "actor 1 and the learner to go on",
        Duration::from_secs(60),
        &logs,
        || {
            let a = status(&statuses, "status/actor/1")
                .map_or(0, |a| a["env_steps"].as_u64().unwrap_or(0));
            let u = status(&statuses, "status/learner/0")
                .map_or(0, |l| l["updates"].as_u64().unwrap_or(0));
            a > before + 40 && u > updates_before + 256
        },
    );

    // Stop actor 1 cleanly: it flushes; every transition it sent was received, without gaps.
    procs.terminate("actor1", Duration::from_secs(20));
    wait_for(
        "the replay service to account for every transition actor 1 sent",
        Duration::from_secs(20),
        &logs,
        || {
            let sent = status(&statuses, "status/actor/1")
                .map_or(0, |a| a["transitions_sent"].as_u64().unwrap_or(0));
            let got = status(&statuses, "status/replay/0")
                .map_or(0, |r| r["actors"]["1"]["transitions"].as_u64().unwrap_or(0));
            sent > 0 && sent == got
        },
    );
    let r = status(&statuses, "status/replay/0").unwrap();
    for a in ["0", "1"] {
        assert_eq!(r["actors"][a]["gaps"], 0, "actor {a}: {}", r["actors"][a]);
        assert_eq!(
            r["actors"][a]["duplicates"], 0,
            "actor {a}: {}",
            r["actors"][a]
        );
    }
    assert!(
        r["table"]["size"].as_u64().unwrap() <= 1000,
        "{}",
        r["table"]
    );
    assert_eq!(r["rejected"]["rejected"], 0, "{}", r["rejected"]);

    procs.terminate("learner", Duration::from_secs(30));
    procs.terminate("replay", Duration::from_secs(30));
    // The learner left a checkpoint, the replay service a snapshot.
    assert!(
        dir.join("learner/checkpoints")
            .read_dir()
            .unwrap()
            .next()
            .is_some()
    );
    assert!(dir.join("replay/snapshot.bin").exists());
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}
