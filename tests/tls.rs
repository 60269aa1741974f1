//! Encrypted links between machines: zenoh's TLS, with certificates made by the repository's
//! own script (scripts/make-certs.sh), between two network namespaces this test creates:
//!
//! ```text
//!   namespace A (10.x.y.1)                                  namespace B (10.x.y.2)
//!   router ◄─tcp/127.0.0.1─ replay, learner  ◄─tls/10.x.y.1:7448─  actor 0
//! ```
//!
//! The router in A listens on loopback (its own roles) and on TLS on the wire, with mutual
//! TLS: the actor in B trains the learner and gets its weights over TLS, and a client in B
//! whose certificate another authority signed, or that has none, is refused by the same
//! router where the actor's certificate is let in.
//!
//! Needs root (network namespaces) and openssl; skips only as tests/two_routers.rs does.

mod support;

use latentdrive_common::status::RoleStatus;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use support::netns::{Machines, run_in, spawn_in};
use support::*;

/// `scripts/make-certs.sh DIR SPECS…`.
fn make_certs(dir: &Path, specs: &[&str]) {
    let out = Command::new(repo_root().join("scripts/make-certs.sh"))
        .arg(dir)
        .args(specs)
        .output()
        .expect("scripts/make-certs.sh runs");
    assert!(
        out.status.success(),
        "make-certs failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The test's configuration with `[net]`'s TLS files set (`cert` empty: none), as `name`.
fn with_tls(config: &Path, name: &str, ca: &Path, cert: Option<(PathBuf, PathBuf)>) -> String {
    let text = std::fs::read_to_string(config).unwrap();
    let (c, k) = cert
        .map(|(c, k)| (c.display().to_string(), k.display().to_string()))
        .unwrap_or_default();
    let tls = format!(
        "[net]\ntls_ca = \"{}\"\ntls_certificate = \"{c}\"\ntls_private_key = \"{k}\"\n",
        ca.display()
    );
    let path = config.with_file_name(name);
    std::fs::write(&path, text.replacen("[net]\n", &tls, 1)).unwrap();
    path.display().to_string()
}

#[test]
fn over_tls_the_loop_runs_between_machines_and_strangers_are_refused() {
    let Some(m) = Machines::create_or_skip() else {
        return;
    };
    let local = "tcp/127.0.0.1:7447";
    let wire = format!("tls/{}:7448", m.addr_a);
    let (dir, config, _run) = setup("tls", local, "");
    let logs = dir.join("logs");
    let (certs, others) = (dir.join("certs"), dir.join("other-ca"));
    make_certs(&certs, &[&format!("router-a={}", m.addr_a), "machine-b"]);
    make_certs(&others, &["stranger"]);
    let pair = |d: &Path, n: &str| Some((d.join(format!("{n}.pem")), d.join(format!("{n}.key"))));
    let ca = certs.join("ca.pem");
    let cfg_a = with_tls(&config, "a.toml", &ca, pair(&certs, "router-a"));
    let cfg_b = with_tls(&config, "b.toml", &ca, pair(&certs, "machine-b"));
    // Trusts the right authority, so it would accept the router: only its own certificate,
    // signed by another authority, or the lack of one, can keep it out.
    let cfg_stranger = with_tls(&config, "stranger.toml", &ca, pair(&others, "stranger"));
    let cfg_none = with_tls(&config, "none.toml", &ca, None);

    let mut procs = Procs(Vec::new());
    let spawn = |procs: &mut Procs, ns: &str, name: &str, cfg: &str, args: &[&str]| {
        let mut a = vec!["--config", cfg];
        a.extend_from_slice(args);
        spawn_in(procs, ns, name, &a, &logs);
    };
    spawn(
        &mut procs,
        &m.a,
        "router-a",
        &cfg_a,
        &["router", "--listen", local, "--listen", &wire],
    );
    spawn(
        &mut procs,
        &m.a,
        "replay",
        &cfg_a,
        &["replay", "--connect", local],
    );
    spawn(
        &mut procs,
        &m.a,
        "learner",
        &cfg_a,
        &["learner", "--connect", local],
    );
    spawn(
        &mut procs,
        &m.b,
        "actor0",
        &cfg_b,
        &["actor", "--id", "0", "--actors", "1", "--connect", &wire],
    );

    let status = |ns: &str, cfg: &str, at: &str, role: &str, secs: &str| -> Option<RoleStatus> {
        let args = [
            "--config",
            cfg,
            "status",
            "--connect",
            at,
            "--role",
            role,
            "--id",
            "0",
            "--timeout",
            secs,
        ];
        let (ok, out) = run_in(ns, &args);
        ok.then(|| RoleStatus::parse(out.trim().as_bytes()).expect("a status of the role's type"))
    };
    // The actor's transitions cross the TLS link and the learner trains on them.
    wait_for(
        "transitions from the actor in B over TLS, and learner updates",
        Duration::from_secs(180),
        &logs,
        || {
            let fed = matches!(
                status(&m.a, &cfg_a, local, "replay", "2"),
                Some(RoleStatus::Replay(r)) if r.actors.get(&0).is_some_and(|x| x.transitions > 0)
            );
            fed && matches!(
                status(&m.a, &cfg_a, local, "learner", "2"),
                Some(RoleStatus::Learner(l)) if l.updates > 0
            )
        },
    );
    // Weights cross back over TLS: the actor acts with a broadcast version; asked from B over
    // the same TLS listener, with B's certificate.
    wait_for(
        "weights from the learner in A reaching the actor in B over TLS",
        Duration::from_secs(180),
        &logs,
        || {
            matches!(
                status(&m.b, &cfg_b, &wire, "actor", "3"),
                Some(RoleStatus::Actor(a)) if a.policy_version >= 1
            )
        },
    );
    // Strangers in B, asking the same router the same question: refused.
    for (who, cfg) in [
        ("a certificate of another authority", &cfg_stranger),
        ("no certificate", &cfg_none),
    ] {
        assert!(
            status(&m.b, cfg, &wire, "replay", "4").is_none(),
            "a client with {who} was let in over TLS"
        );
    }
    // The control: B's own certificate gets the answer the strangers did not.
    assert!(
        matches!(
            status(&m.b, &cfg_b, &wire, "replay", "4"),
            Some(RoleStatus::Replay(_))
        ),
        "the replay service does not answer B over TLS"
    );
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}
