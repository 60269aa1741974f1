//! `latentdrive monitor` and `latentdrive status` as a user runs them: they keep their own
//! deadlines, stop on SIGTERM, and find the run live on the router when none is named. The
//! router (and the runs' liveliness tokens) live in this test process, on loopback; every wait
//! has a deadline, and a child still running at its deadline is killed and the test fails.

mod support;

use latentdrive::monitor::Snapshot;
use latentdrive_common::keys::{Keys, Role};
use latentdrive_common::net::Presence;
use latentdrive_common::status::ActorStatus;
use std::io::Read;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use support::{free_port, router_session as router};

/// The binary, with none of the environment that would name a run or a configuration.
fn bin(args: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_latentdrive"));
    cmd.args(args)
        .env_remove("LATENTDRIVE_CONFIG")
        .env_remove("LATENTDRIVE_ACTOR_ID")
        .env_remove("ZENOH_CONFIG")
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd
}

/// A child whose output is read as it comes; killed when dropped.
struct Running {
    child: Child,
    stdout: Arc<Mutex<String>>,
    stderr: Arc<Mutex<String>>,
    started: Instant,
}

fn drain(from: impl Read + Send + 'static) -> Arc<Mutex<String>> {
    let text = Arc::new(Mutex::new(String::new()));
    let t = text.clone();
    std::thread::spawn(move || {
        let mut from = from;
        let mut buf = [0u8; 4096];
        while let Ok(n) = from.read(&mut buf) {
            if n == 0 {
                break;
            }
            t.lock()
                .unwrap()
                .push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    });
    text
}

impl Running {
    fn start(mut cmd: Command) -> Running {
        let mut child = cmd.spawn().unwrap();
        let stdout = drain(child.stdout.take().unwrap());
        let stderr = drain(child.stderr.take().unwrap());
        Running {
            child,
            stdout,
            stderr,
            started: Instant::now(),
        }
    }

    fn out(&self) -> String {
        self.stdout.lock().unwrap().clone()
    }

    fn err(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Waits until `cond` holds of (stdout, stderr); kills the child and fails at `timeout`.
    fn wait_output(&mut self, what: &str, timeout: Duration, cond: impl Fn(&str, &str) -> bool) {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if cond(&self.out(), &self.err()) {
                return;
            }
            if let Some(s) = self.child.try_wait().unwrap() {
                panic!("exited ({s}) before {what}\n{}\n{}", self.out(), self.err());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        panic!(
            "no {what} within {timeout:?}\n{}\n{}",
            self.out(),
            self.err()
        );
    }

    /// Waits for the child to exit; kills it and fails at `timeout`. The output is all read.
    fn wait_exit(&mut self, timeout: Duration) -> (ExitStatus, String, String) {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                // The readers end with the pipes; give them a moment to take the last bytes.
                std::thread::sleep(Duration::from_millis(100));
                return (s, self.out(), self.err());
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "still running {timeout:?} on (killed)\n{}\n{}",
                    self.out(),
                    self.err()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn terminate(&mut self) {
        let status = Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status()
            .unwrap();
        assert!(status.success());
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Actor 0 of `run` as the router sees it: its liveliness token, and its status answered on
/// query.
fn stand_in_actor(router: &zenoh::Session, run: &str) -> Presence {
    let keys = Keys::new(run).unwrap();
    let mut presence = Presence::declare(router, &keys, Role::Actor, "0").unwrap();
    let mut status = ActorStatus::new(0, 2);
    status.env_steps = 1234;
    presence.publish(&status, Duration::ZERO, true);
    presence
}

fn nobody() -> String {
    format!("tcp/127.0.0.1:{}", free_port())
}

#[test]
fn monitor_once_with_no_router_gives_up_at_its_deadline() {
    let endpoint = nobody();
    let mut monitor = Running::start(bin(&[
        "monitor",
        "--connect",
        &endpoint,
        "--once-after",
        "2",
    ]));
    let (status, _, err) = monitor.wait_exit(Duration::from_secs(15));
    let took = monitor.started.elapsed();
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("no router answered at {endpoint} within 2 s")),
        "{err}"
    );
    assert!(took < Duration::from_secs(8), "took {took:?}\n{err}");
}

#[test]
fn status_with_no_router_says_where_it_looked() {
    let endpoint = nobody();
    let mut status = Running::start(bin(&[
        "status",
        "--role",
        "replay",
        "--timeout",
        "1",
        "--connect",
        &endpoint,
    ]));
    let (code, _, err) = status.wait_exit(Duration::from_secs(15));
    assert_eq!(code.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("no router answered at {endpoint} within 1 s")),
        "{err}"
    );
}

#[test]
fn a_monitor_waiting_for_its_router_stops_on_sigterm() {
    let endpoint = nobody();
    let mut monitor = Running::start(bin(&["monitor", "--connect", &endpoint]));
    // The signal handler is in place once it says what it waits for.
    monitor.wait_output(
        "the line saying it waits for a router",
        Duration::from_secs(10),
        |_, err| err.contains("waiting until a router answers"),
    );
    std::thread::sleep(Duration::from_millis(500));
    let asked = Instant::now();
    monitor.terminate();
    let (status, _, err) = monitor.wait_exit(Duration::from_secs(10));
    assert!(asked.elapsed() < Duration::from_secs(3), "{err}");
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains("stopped after") && err.contains(&endpoint),
        "{err}"
    );
}

#[test]
fn a_monitor_of_a_live_run_stops_on_sigterm() {
    let endpoint = nobody();
    let router = router(&endpoint);
    let _actor = stand_in_actor(&router, "general");
    let mut monitor = Running::start(bin(&["monitor", "--connect", &endpoint]));
    monitor.wait_output(
        "the table of run general with its actor",
        Duration::from_secs(15),
        |out, _| out.contains("run latentdrive/general   actors alive: 1"),
    );
    let asked = Instant::now();
    monitor.terminate();
    let (status, _, err) = monitor.wait_exit(Duration::from_secs(10));
    assert!(asked.elapsed() < Duration::from_secs(3), "{err}");
    assert_eq!(status.code(), Some(0), "{err}");
}

#[test]
fn monitor_and_status_find_the_one_live_run() {
    let endpoint = nobody();
    let router = router(&endpoint);
    let _actor = stand_in_actor(&router, "general");
    let mut monitor = Running::start(bin(&[
        "monitor",
        "--connect",
        &endpoint,
        "--once-after",
        "1",
        "--json",
    ]));
    let (status, out, err) = monitor.wait_exit(Duration::from_secs(20));
    assert!(status.success(), "{err}");
    let seen: Snapshot = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(seen.run, "latentdrive/general", "{seen:?}");
    assert_eq!(seen.actors_alive, ["0"], "{seen:?}");
    assert_eq!(seen.actors.len(), 1, "{seen:?}");
    assert_eq!(seen.actors[0].env_steps, 1234, "{seen:?}");

    let mut status = Running::start(bin(&[
        "status",
        "--role",
        "actor",
        "--timeout",
        "3",
        "--connect",
        &endpoint,
    ]));
    let (code, out, err) = status.wait_exit(Duration::from_secs(20));
    assert!(code.success(), "{err}");
    let a: ActorStatus = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(a.env_steps, 1234);
}

#[test]
fn with_two_live_runs_they_are_listed_unless_one_is_named() {
    let endpoint = nobody();
    let router = router(&endpoint);
    let _general = stand_in_actor(&router, "general");
    let _best = stand_in_actor(&router, "best");
    for args in [
        &["monitor", "--once-after", "1", "--json"][..],
        &["status", "--role", "actor", "--timeout", "3"][..],
    ] {
        let mut cmd = bin(args);
        cmd.args(["--connect", &endpoint]);
        let (status, out, err) = Running::start(cmd).wait_exit(Duration::from_secs(20));
        assert_eq!(status.code(), Some(1), "{args:?}: {out}\n{err}");
        assert!(
            err.contains(&format!(
                "2 runs are live on {endpoint}: best, general; pick one with --run NAME"
            )),
            "{args:?}: {err}"
        );
        assert!(out.is_empty(), "{args:?}: {out}");
    }
    let mut cmd = bin(&["monitor", "--once-after", "1", "--json", "--run", "best"]);
    cmd.args(["--connect", &endpoint]);
    let (status, out, err) = Running::start(cmd).wait_exit(Duration::from_secs(20));
    assert!(status.success(), "{err}");
    let seen: Snapshot = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(seen.run, "latentdrive/best", "{seen:?}");
    assert_eq!(seen.actors_alive, ["0"], "{seen:?}");
}

#[test]
fn with_no_live_run_the_monitor_says_so() {
    let endpoint = nobody();
    let _router = router(&endpoint);
    let cmd = bin(&["monitor", "--once-after", "1", "--connect", &endpoint]);
    let (status, out, err) = Running::start(cmd).wait_exit(Duration::from_secs(20));
    assert_eq!(status.code(), Some(1), "{out}\n{err}");
    assert!(
        err.contains(&format!("no run is live on {endpoint}")) && err.contains("--run NAME"),
        "{err}"
    );
}
