//! Helpers of the system tests: child processes that die with the test, deadlines that
//! print the children's logs, a router in the test process that collects status messages.
#![allow(dead_code)]

use latentdrive_common::status::{ActorStatus, LearnerStatus, ReplayStatus, RoleStatus};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

pub mod netns;

/// Children that are killed when dropped.
pub struct Procs(pub Vec<(String, Child)>);

impl Drop for Procs {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Procs {
    pub fn spawn(&mut self, name: &str, config: &Path, args: &[&str], log: &Path) {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_latentdrive"));
        cmd.arg("--config").arg(config).args(args);
        self.spawn_command(name, cmd, log);
    }

    /// Starts `cmd` with its output in `log/<name>.log`.
    pub fn spawn_command(&mut self, name: &str, mut cmd: Command, log: &Path) {
        let out = std::fs::File::create(log.join(format!("{name}.log"))).unwrap();
        let child = cmd
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap();
        self.0.push((name.to_string(), child));
    }

    pub fn get(&mut self, name: &str) -> &mut Child {
        &mut self.0.iter_mut().find(|(n, _)| n == name).unwrap().1
    }

    pub fn terminate(&mut self, name: &str, patience: Duration) {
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

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// What a finished command printed: its exit status, stdout and stderr.
pub struct Ran {
    pub status: std::process::ExitStatus,
    pub stdout: String,
    pub stderr: String,
}

/// Runs `cmd` (stdin closed, stdout and stderr to `out` and `err`) and waits at most
/// `timeout` for it; past that it is killed and the test fails with its stderr.
pub fn run_within(mut cmd: Command, out: &Path, err: &Path, timeout: Duration) -> Ran {
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(out).unwrap())
        .stderr(std::fs::File::create(err).unwrap())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + timeout;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "{cmd:?} did not end within {} s:\n{}",
                timeout.as_secs(),
                std::fs::read_to_string(err).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    Ran {
        status,
        stdout: std::fs::read_to_string(out).unwrap_or_default(),
        stderr: std::fs::read_to_string(err).unwrap_or_default(),
    }
}

/// The latest status on each key (relative to `latentdrive/<run>/`), as the roles' own types.
pub type Statuses = Arc<Mutex<BTreeMap<String, RoleStatus>>>;

pub fn wait_for(what: &str, timeout: Duration, logs: &Path, mut cond: impl FnMut() -> bool) {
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

/// Status messages that did not read as their role's type.
pub static INVALID_STATUSES: Mutex<Vec<String>> = Mutex::new(Vec::new());

pub fn status(s: &Statuses, key: &str) -> Option<RoleStatus> {
    let invalid = INVALID_STATUSES.lock().unwrap();
    assert!(
        invalid.is_empty(),
        "status messages that do not read: {invalid:?}"
    );
    s.lock().unwrap().get(key).cloned()
}

/// `status/replay/0`.
pub fn replay(s: &Statuses) -> Option<ReplayStatus> {
    match status(s, "status/replay/0")? {
        RoleStatus::Replay(r) => Some(r),
        other => panic!("a {} status on the replay's key", other.role()),
    }
}

/// `status/learner/0`.
pub fn learner(s: &Statuses) -> Option<LearnerStatus> {
    match status(s, "status/learner/0")? {
        RoleStatus::Learner(l) => Some(l),
        other => panic!("a {} status on the learner's key", other.role()),
    }
}

/// `status/actor/<id>`.
pub fn actor(s: &Statuses, id: u32) -> Option<ActorStatus> {
    match status(s, &format!("status/actor/{id}"))? {
        RoleStatus::Actor(a) => Some(a),
        other => panic!("a {} status on an actor's key", other.role()),
    }
}

/// A zenoh router on `endpoint` in this process (no multicast scouting).
pub fn router_session(endpoint: &str) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""router""#).unwrap();
    c.insert_json5("listen/endpoints", &format!(r#"["{endpoint}"]"#))
        .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    zenoh::open(c).wait().unwrap()
}

/// A zenoh router on `endpoint` in this process, collecting every status of `run` (keys
/// relative to `latentdrive/<run>/`).
pub struct Router {
    pub session: zenoh::Session,
    pub statuses: Statuses,
    /// Set by a test that publishes hostile status messages itself: a status that does not
    /// read, or not as its key's role, is then counted in `refused` instead of failing every
    /// later read (it is never kept either way).
    pub hostile: Arc<AtomicBool>,
    pub refused: Arc<AtomicU64>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Router {
    pub fn start(endpoint: &str, run: &str, statuses: Statuses) -> Router {
        let session = router_session(endpoint);
        let s2 = statuses.clone();
        let (hostile, refused) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicU64::new(0)),
        );
        let (h2, r2) = (hostile.clone(), refused.clone());
        let prefix = format!("latentdrive/{run}/");
        let sub = session
            .declare_subscriber(format!("latentdrive/{run}/status/**"))
            .callback(move |s| {
                let k = s
                    .key_expr()
                    .as_str()
                    .trim_start_matches(&prefix)
                    .to_string();
                // A status that does not read as its key's role's type is a broken contract:
                // it is kept as such, and the test that reads any status fails on it.
                let key_role = k.rsplit('/').nth(1).unwrap_or_default().to_string();
                let what = match RoleStatus::parse(&s.payload().to_bytes()) {
                    Ok(v) if v.role().name() == key_role => {
                        s2.lock().unwrap().insert(k, v);
                        return;
                    }
                    Ok(v) => format!("a {} status", v.role().name()),
                    Err(e) => e.to_string(),
                };
                if h2.load(Ordering::SeqCst) {
                    r2.fetch_add(1, Ordering::SeqCst);
                } else {
                    INVALID_STATUSES
                        .lock()
                        .unwrap()
                        .push(format!("{k}: {what}"));
                }
            })
            .wait()
            .unwrap();
        Router {
            session,
            statuses,
            hostile,
            refused,
            _sub: sub,
        }
    }

    /// How many liveliness tokens match `key`.
    pub fn tokens(&self, key: &str) -> usize {
        let replies = self
            .session
            .liveliness()
            .get(key)
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        let mut n = 0;
        while let Ok(Some(r)) = replies.recv_timeout(Duration::from_secs(2)) {
            if r.result().is_ok() {
                n += 1;
            }
        }
        n
    }
}

/// A run folder with a config for the roles, connecting to `endpoint`.
pub fn setup(name: &str, endpoint: &str, extra: &str) -> (PathBuf, PathBuf, String) {
    let dir = std::env::temp_dir().join(format!("latentdrive-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("logs")).unwrap();
    let run = format!("{name}{}", std::process::id());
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
{extra}
"#,
            dir.display(),
            encoder.display()
        ),
    )
    .unwrap();
    (dir, config, run)
}
