//! Two "machines" for the system tests: two network namespaces joined by a veth pair (like two
//! hosts on one switch), made by the test and removed when it ends, and `latentdrive` run
//! inside either. Needs root.

use super::Procs;
use std::path::Path;
use std::process::{Command, Stdio};

pub fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

/// Two namespaces joined by a veth pair; removed on drop.
pub struct Machines {
    pub a: String,
    pub b: String,
    pub addr_a: String,
    pub addr_b: String,
}

impl Machines {
    /// The two namespaces, or `None` where the test may skip (no root, and
    /// LATENTDRIVE_SKIP_NETNS=1 without LATENTDRIVE_REQUIRE_NETNS); fails otherwise.
    pub fn create_or_skip() -> Option<Machines> {
        let m = Machines::create();
        if m.is_none() {
            let skip = std::env::var("LATENTDRIVE_SKIP_NETNS").is_ok_and(|v| v == "1")
                && std::env::var_os("LATENTDRIVE_REQUIRE_NETNS").is_none();
            assert!(
                skip,
                "cannot create network namespaces (root and iproute2 needed); \
                 LATENTDRIVE_SKIP_NETNS=1 skips this test on purpose"
            );
            eprintln!("skipped on purpose (LATENTDRIVE_SKIP_NETNS=1): no network namespaces");
        }
        m
    }

    fn create() -> Option<Machines> {
        let pid = std::process::id();
        let (a, b) = (format!("lda{pid}"), format!("ldb{pid}"));
        let (va, vb) = (format!("lva{pid}"), format!("lvb{pid}"));
        let net = format!("10.213.{}", pid % 250);
        let m = Machines {
            a: a.clone(),
            b: b.clone(),
            addr_a: format!("{net}.1"),
            addr_b: format!("{net}.2"),
        };
        let steps: Vec<Vec<String>> = vec![
            vec!["netns".into(), "add".into(), a.clone()],
            vec!["netns".into(), "add".into(), b.clone()],
            vec![
                "link".into(),
                "add".into(),
                va.clone(),
                "type".into(),
                "veth".into(),
                "peer".into(),
                "name".into(),
                vb.clone(),
            ],
            vec![
                "link".into(),
                "set".into(),
                va.clone(),
                "netns".into(),
                a.clone(),
            ],
            vec![
                "link".into(),
                "set".into(),
                vb.clone(),
                "netns".into(),
                b.clone(),
            ],
        ];
        for s in &steps {
            let s: Vec<&str> = s.iter().map(String::as_str).collect();
            if !ip(&s) {
                return None;
            }
        }
        for (ns, dev, addr) in [
            (&a, &va, format!("{net}.1/24")),
            (&b, &vb, format!("{net}.2/24")),
        ] {
            let ok = ip(&["-n", ns, "addr", "add", &addr, "dev", dev])
                && ip(&["-n", ns, "link", "set", dev, "up"])
                && ip(&["-n", ns, "link", "set", "lo", "up"]);
            if !ok {
                return None;
            }
        }
        Some(m)
    }

    /// Cuts B off the network (its end of the wire goes down), or reconnects it.
    pub fn set_b(&self, up: bool) {
        let dev = format!("lvb{}", std::process::id());
        let state = if up { "up" } else { "down" };
        assert!(ip(&["-n", &self.b, "link", "set", &dev, state]));
    }
}

impl Drop for Machines {
    fn drop(&mut self) {
        // Deleting a namespace kills nothing by itself: the test's children die with `Procs`.
        ip(&["netns", "del", &self.a]);
        ip(&["netns", "del", &self.b]);
    }
}

/// `latentdrive ARGS` inside namespace `ns`, output to `logs/<name>.log`.
pub fn spawn_in(procs: &mut Procs, ns: &str, name: &str, args: &[&str], logs: &Path) {
    let mut cmd = Command::new("ip");
    cmd.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_latentdrive")])
        .args(args);
    procs.spawn_command(name, cmd, logs);
}

/// `latentdrive ARGS` inside `ns`, to completion: (success, stdout).
pub fn run_in(ns: &str, args: &[&str]) -> (bool, String) {
    let out = Command::new("ip")
        .args(["netns", "exec", ns, env!("CARGO_BIN_EXE_latentdrive")])
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
    )
}
