//! Extra machines: one zenoh router per machine, the routers connected to each other, every
//! role a client of its own machine's router. Two "machines" are two network namespaces that
//! this test creates (joined by a veth pair, like two hosts on one switch) and removes:
//!
//! ```text
//!   namespace A (10.x.y.1)                         namespace B (10.x.y.2)
//!   router ◄── replay, learner, monitor   ◄─veth─►  router ◄── actor 0, actor 1
//! ```
//!
//! It asserts that the actors behind the second router contribute transitions the learner
//! trains on, that weights reach them, that the monitor in A sees them, that cutting B off
//! is noticed within a few seconds (the tuned liveliness lease), and that through a 30 s cut
//! the actors in B act on their last weights, hold their batches in a bounded outbox, reconnect
//! by themselves and deliver them, with what was lost listed by sequence number.
//!
//! Needs root (network namespaces). Without it the test fails, unless it is skipped on purpose
//! with LATENTDRIVE_SKIP_NETNS=1 (which `scripts/test.sh` sets, and says so, when it does not
//! run as root; CI runs as root and sets LATENTDRIVE_REQUIRE_NETNS=1, so it cannot skip).

mod support;

use latentdrive::monitor::Snapshot;
use latentdrive_common::status::RoleStatus;

use std::time::{Duration, Instant};
use support::netns::{Machines, run_in, spawn_in};
use support::*;

#[test]
fn actors_behind_a_second_router_feed_the_learner() {
    let Some(m) = Machines::create_or_skip() else {
        return;
    };
    let local = "tcp/127.0.0.1:7447";
    let router_a = format!("tcp/{}:7447", m.addr_a);
    let (dir, config, run) = setup("tworouters", local, "");
    let logs = dir.join("logs");
    let cfg = config.display().to_string();
    let role = |args: &[&str]| -> Vec<String> {
        let mut v = vec!["--config".to_string(), cfg.clone()];
        v.extend(args.iter().map(|s| s.to_string()));
        v
    };
    let mut procs = Procs(Vec::new());
    let spawn = |procs: &mut Procs, ns: &str, name: &str, args: Vec<String>| {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        spawn_in(procs, ns, name, &a, &logs);
    };
    spawn(
        &mut procs,
        &m.a,
        "router-a",
        role(&["router", "--listen", "tcp/0.0.0.0:7447"]),
    );
    spawn(
        &mut procs,
        &m.b,
        "router-b",
        role(&[
            "router",
            "--listen",
            "tcp/0.0.0.0:7447",
            "--connect",
            &router_a,
        ]),
    );
    spawn(
        &mut procs,
        &m.a,
        "replay",
        role(&["replay", "--connect", local]),
    );
    spawn(
        &mut procs,
        &m.a,
        "learner",
        role(&["learner", "--connect", local]),
    );
    for i in ["0", "1"] {
        spawn(
            &mut procs,
            &m.b,
            &format!("actor{i}"),
            role(&["actor", "--id", i, "--actors", "2", "--connect", local]),
        );
    }

    let status_within = |ns: &str, role_name: &str, id: &str, secs: &str| -> Option<RoleStatus> {
        let (ok, out) = run_in(
            ns,
            &[
                "--config",
                &cfg,
                "status",
                "--connect",
                local,
                "--role",
                role_name,
                "--id",
                id,
                "--timeout",
                secs,
            ],
        );
        // An answer that does not read as the role's status is a broken contract.
        ok.then(|| RoleStatus::parse(out.trim().as_bytes()).expect("a status of the role's type"))
    };
    let status_in = |ns: &str, role_name: &str, id: &str| status_within(ns, role_name, id, "2");
    // The replay service in A holds transitions from both actors in B, and the learner trains.
    wait_for(
        "transitions from both actors behind router B, and learner updates",
        Duration::from_secs(180),
        &logs,
        || {
            let fed = match status_in(&m.a, "replay", "0") {
                Some(RoleStatus::Replay(r)) => {
                    (0..2).all(|a| r.actors.get(&a).is_some_and(|x| x.transitions > 0))
                }
                _ => false,
            };
            let learning = matches!(
                status_in(&m.a, "learner", "0"),
                Some(RoleStatus::Learner(l)) if l.updates > 0
            );
            fed && learning
        },
    );
    // Weights cross back: both actors act with a broadcast version.
    wait_for(
        "weights from the learner in A reaching both actors in B",
        Duration::from_secs(180),
        &logs,
        || {
            ["0", "1"].iter().all(|i| {
                matches!(status_in(&m.b, "actor", i), Some(RoleStatus::Actor(a)) if a.policy_version >= 1)
            })
        },
    );
    // The monitor in A sees both actors.
    let monitor = |secs: &str| -> Option<Snapshot> {
        let (ok, out) = run_in(
            &m.a,
            &[
                "monitor",
                "--connect",
                local,
                "--run",
                &run,
                "--once-after",
                secs,
                "--json",
            ],
        );
        ok.then(|| serde_json::from_str(out.trim()).expect("a monitor snapshot"))
    };
    let seen = monitor("3").expect("the monitor answers");
    assert_eq!(seen.actors_alive, ["0", "1"], "{seen:?}");

    // Cut machine B off: its actors' liveliness tokens vanish within a few seconds (lease 2 s
    // in this test's configuration, 3 s by default), not zenoh's default 10 s.
    m.set_b(false);
    let cut_at = Instant::now();
    let mut noticed = None;
    while cut_at.elapsed() < Duration::from_secs(15) {
        // (A replay status shows the monitor had time to hear the run.)
        if monitor("1.5").is_some_and(|s| s.actors_alive.is_empty() && !s.replay.is_empty()) {
            noticed = Some(cut_at.elapsed());
            break;
        }
    }
    let noticed = noticed.expect("a cut-off machine's actors still looked alive after 15 s");
    eprintln!(
        "cut-off actors noticed after {:.1} s",
        noticed.as_secs_f64()
    );
    assert!(
        noticed < Duration::from_secs(8),
        "noticed only after {noticed:?}"
    );

    // A 30 s cut: the actors in B go on acting on their last weights and hold their batches in
    // a bounded outbox (4096 batches; past that the oldest are dropped and counted).
    let actor_in_b = |i: &str| match status_within(&m.b, "actor", i, "5") {
        Some(RoleStatus::Actor(a)) => Some(a),
        _ => None,
    };
    let answers_at = Instant::now();
    let mut during = Vec::new();
    for i in ["0", "1"] {
        let deadline = Instant::now() + Duration::from_secs(25);
        loop {
            if let Some(a) = actor_in_b(i) {
                during.push(a);
                break;
            }
            assert!(Instant::now() < deadline, "actor {i} in B does not answer");
            std::thread::sleep(Duration::from_millis(500));
        }
    }
    // (Queries inside B go unanswered for several seconds after the cut, while its router
    // still routes them to A: retried.)
    eprintln!(
        "actors in B answer again {:.1} s after the cut",
        answers_at.elapsed().as_secs_f64()
    );
    std::thread::sleep(Duration::from_secs(30).saturating_sub(cut_at.elapsed()));
    for (i, before) in ["0", "1"].iter().zip(&during) {
        let a = actor_in_b(i).expect("actor in B reports");
        assert!(
            a.env_steps > before.env_steps && !a.replay_alive,
            "actor {i} stopped acting, or saw a replay service, while cut off: {a:?}"
        );
        assert!(
            a.outbox_batches > 0 && a.outbox_batches <= 4096,
            "actor {i}: {} batches held",
            a.outbox_batches
        );
        assert_eq!(
            a.policy_version, before.policy_version,
            "actor {i}: weights while cut off"
        );
    }
    m.set_b(true);
    let back_at = Instant::now();
    wait_for(
        "the actors to reconnect by themselves and deliver what they held",
        Duration::from_secs(90),
        &logs,
        || {
            monitor("1.5").is_some_and(|s| s.actors_alive.len() == 2)
                && ["0", "1"]
                    .iter()
                    .all(|i| actor_in_b(i).is_some_and(|a| a.replay_alive && a.outbox_batches == 0))
        },
    );
    eprintln!(
        "after a 30 s cut: reconnected and the outboxes delivered {:.1} s after the link came back",
        back_at.elapsed().as_secs_f64()
    );
    // What was lost is exactly accounted: every sequence number the replay service did not
    // get is in its record of the actor, as ranges.
    let Some(RoleStatus::Replay(r)) = status_in(&m.a, "replay", "0") else {
        panic!("no replay status after the cut");
    };
    for i in 0..2u32 {
        let rec = &r.actors[&i];
        let counter = latentdrive_common::sequence::counter(rec.last_sequence);
        let in_ranges: u64 = rec.missing.iter().map(|[a, b]| b - a + 1).sum();
        assert_eq!(rec.restarts, 0, "actor {i}");
        assert_eq!(
            rec.batches + rec.gaps,
            counter + 1,
            "actor {i}: received and missing do not add up to its sequence numbers: {rec:?}"
        );
        assert_eq!(in_ranges, rec.gaps, "actor {i}: {rec:?}");
        let a = actor_in_b(&i.to_string()).expect("actor in B reports");
        eprintln!(
            "actor {i}: {} batches sent, {} received, {} lost ({:?}), {} dropped from its outbox",
            a.batches_sent, rec.batches, rec.gaps, rec.missing, a.dropped_batches
        );
        // At least once (the default), not even what was on its way when the link went: the
        // actor resent it once acknowledgements stopped, and nothing came twice. (At most once,
        // that was lost; before the actor also required a fresh pace signal, 60 % of a 30 s
        // cut's batches were: zenoh kept the replay's token alive on B's side of the cut.)
        assert_eq!(
            (rec.gaps, a.dropped_batches),
            (0, 0),
            "actor {i}: lost batches: {rec:?}"
        );
    }

    drop(procs);
    drop(m);
    let _ = std::fs::remove_dir_all(&dir);
}
