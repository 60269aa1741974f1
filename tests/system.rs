//! The distributed loop as separate processes on loopback: a zenoh router in this test
//! process, the replay service, the learner and actors as `latentdrive` child processes.
//! Every wait has a deadline; every child is killed when the test ends, pass or fail.

mod support;

use latentdrive::monitor::Snapshot;

use std::time::Duration;
use support::*;

#[test]
fn replay_learner_and_two_actors_as_processes() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (dir, config, run) = setup("system", &endpoint, "");
    let logs = dir.join("logs");
    let router = Router::start(&endpoint, &run, Statuses::default());
    let statuses = router.statuses.clone();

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
        || learner(&statuses).is_some_and(|l| l.updates > 600),
    );
    let l = learner(&statuses).unwrap();
    let (updates, version) = (l.updates, l.weights_version);
    assert_eq!(
        version,
        updates / 256,
        "version {version} at {updates} updates"
    );

    // The monitor sees the run from any zenoh endpoint.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_latentdrive"))
        .args(["monitor", "--connect", &endpoint, "--run", &run])
        .args(["--once-after", "3", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: Snapshot = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(seen.actors_alive, ["0", "1"], "{seen:?}");
    assert_eq!(
        (seen.replay.len(), seen.learner.len(), seen.actors.len()),
        (1, 1, 2)
    );
    assert!(seen.learner[0].updates >= updates, "{:?}", seen.learner[0]);

    // Actors act with the new weights: the versions in their transitions rise.
    wait_for(
        "both actors' transitions to carry weights version ≥ 1",
        Duration::from_secs(60),
        &logs,
        || {
            replay(&statuses).is_some_and(|r| {
                (0..2).all(|a| r.actors.get(&a).is_some_and(|x| x.max_policy_version >= 1))
            })
        },
    );

    // Kill one actor: the other and the learner go on, and its liveliness token goes away.
    let before = actor(&statuses, 1).unwrap().env_steps;
    let updates_before = learner(&statuses).unwrap().updates;
    procs.get("actor0").kill().unwrap();
    let _ = procs.get("actor0").wait();
    wait_for(
        "actor 0's liveliness token to disappear",
        Duration::from_secs(15),
        &logs,
        || router.tokens(&format!("latentdrive/{run}/alive/actor/*")) == 1,
    );
    wait_for(
        "actor 1 and the learner to go on",
        Duration::from_secs(60),
        &logs,
        || {
            actor(&statuses, 1).unwrap().env_steps > before + 40
                && learner(&statuses).unwrap().updates > updates_before + 256
        },
    );

    // Stop actor 1 cleanly: it flushes; every transition it sent was received, without gaps.
    procs.terminate("actor1", Duration::from_secs(20));
    wait_for(
        "the replay service to account for every transition actor 1 sent",
        Duration::from_secs(20),
        &logs,
        || {
            let sent = actor(&statuses, 1).unwrap().transitions_sent;
            let got = replay(&statuses)
                .unwrap()
                .actors
                .get(&1)
                .map(|a| a.transitions);
            sent > 0 && Some(sent) == got
        },
    );
    let r = replay(&statuses).unwrap();
    for a in [0, 1] {
        let record = &r.actors[&a];
        assert_eq!(
            (record.gaps, record.duplicates),
            (0, 0),
            "actor {a}: {record:?}"
        );
    }
    assert!(r.table.size <= 1000, "{:?}", r.table);
    assert_eq!(r.rejected.rejected, 0, "{:?}", r.rejected);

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

#[test]
fn killed_replay_service_and_router_come_back_without_losing_accepted_data() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (dir, config, run) = setup("restart", &endpoint, "");
    let logs = dir.join("logs");
    let statuses = Statuses::default();
    let mut router = Some(Router::start(&endpoint, &run, statuses.clone()));

    let mut procs = Procs(Vec::new());
    procs.spawn("replay", &config, &["replay"], &logs);
    procs.spawn("learner", &config, &["learner"], &logs);
    procs.spawn("actor0", &config, &["actor", "--id", "0"], &logs);
    wait_for(
        "500 accepted transitions",
        Duration::from_secs(150),
        &logs,
        || replay(&statuses).is_some_and(|r| r.env_steps >= 500),
    );

    // SIGKILL, twice in a row (the second right after a restore): no final snapshot; the
    // write-ahead log must carry everything accepted, and the counters must not go back.
    let mut current = "replay".to_string();
    for round in 0..2 {
        std::thread::sleep(Duration::from_millis(500));
        let before = replay(&statuses).unwrap();
        procs.get(&current).kill().unwrap();
        let _ = procs.get(&current).wait();
        statuses.lock().unwrap().remove("status/replay/0");
        std::thread::sleep(Duration::from_secs(2));
        current = format!("replay-again-{round}");
        procs.spawn(&current, &config, &["replay"], &logs);
        wait_for(
            "the restarted replay service to report",
            Duration::from_secs(30),
            &logs,
            || replay(&statuses).is_some(),
        );
        let after = replay(&statuses).unwrap();
        assert!(
            after.env_steps >= before.env_steps
                && after.table.inserts >= before.table.inserts
                && after.table.size >= before.table.size,
            "kill {round}: accepted {}, inserted {}, held {} before; {}, {}, {} after",
            before.env_steps,
            before.table.inserts,
            before.table.size,
            after.env_steps,
            after.table.inserts,
            after.table.size
        );
        // What the actor sent while no service listened is counted as lost, per actor.
        assert_eq!(
            after
                .actors
                .get(&0)
                .map(|a| a.last_sequence >= before.actors[&0].last_sequence),
            Some(true),
            "kill {round}: the actor's last accepted sequence number went back"
        );
        let recovered = after.env_steps;
        wait_for(
            "the actor to deliver to the new replay service and the learner to sample from it",
            Duration::from_secs(60),
            &logs,
            || {
                replay(&statuses)
                    .is_some_and(|r| r.env_steps > recovered + 200 && r.batches_served > 50)
            },
        );
    }

    // The router goes away and comes back on the same port: every client reconnects.
    drop(router.take());
    statuses.lock().unwrap().clear();
    std::thread::sleep(Duration::from_secs(3));
    let router = Router::start(&endpoint, &run, statuses.clone());
    wait_for(
        "every role to report through the new router",
        Duration::from_secs(60),
        &logs,
        || {
            ["status/replay/0", "status/learner/0", "status/actor/0"]
                .iter()
                .all(|k| status(&statuses, k).is_some())
        },
    );
    let steps = replay(&statuses).unwrap().env_steps;
    wait_for(
        "transitions to flow again after the router's return",
        Duration::from_secs(60),
        &logs,
        || replay(&statuses).is_some_and(|r| r.env_steps > steps + 100),
    );
    assert_eq!(router.tokens(&format!("latentdrive/{run}/alive/**")), 3);
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Resident memory of process `pid`, bytes (Linux).
fn rss_bytes(pid: u32) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    text.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

fn signal(pid: u32, sig: &str) {
    let ok = std::process::Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "kill {sig} {pid}");
}

#[test]
fn a_frozen_replay_service_stalls_nobody_and_the_run_resumes_after_it_thaws() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (dir, config, run) = setup("frozen", &endpoint, "");
    let logs = dir.join("logs");
    let statuses = Statuses::default();
    let _router = Router::start(&endpoint, &run, statuses.clone());
    let mut procs = Procs(Vec::new());
    procs.spawn("replay", &config, &["replay"], &logs);
    procs.spawn("learner", &config, &["learner"], &logs);
    procs.spawn("actor0", &config, &["actor", "--id", "0"], &logs);
    wait_for(
        "the learner to update",
        Duration::from_secs(150),
        &logs,
        || learner(&statuses).is_some_and(|l| l.updates > 100),
    );
    let pids = ["learner", "actor0"].map(|n| procs.get(n).id());
    let rss_before = pids.map(rss_bytes);

    // SIGSTOP for longer than the 3 s zenoh lease: the others must neither hang nor grow.
    let replay_pid = procs.get("replay").id();
    let before = replay(&statuses).unwrap();
    let frozen_at = actor(&statuses, 0).unwrap().t_ms;
    signal(replay_pid, "-STOP");
    std::thread::sleep(Duration::from_secs(14));
    let during = actor(&statuses, 0).unwrap();
    let rss_during = pids.map(rss_bytes);
    signal(replay_pid, "-CONT");
    // The actor kept reporting (it was not blocked on a dead peer).
    assert!(
        during.t_ms > frozen_at + 8_000,
        "the actor's status stopped while the replay service was frozen ({} → {})",
        frozen_at,
        during.t_ms
    );
    for ((name, b), d) in ["learner", "actor"].iter().zip(rss_before).zip(rss_during) {
        assert!(
            d < b + (256 << 20),
            "{name}: resident memory {b} → {d} bytes while the replay service was frozen"
        );
    }
    // Thawed, without a restart: inserts and sampling go on.
    wait_for(
        "transitions and samples to flow again after SIGCONT",
        Duration::from_secs(60),
        &logs,
        || {
            replay(&statuses).is_some_and(|r| {
                r.env_steps > before.env_steps + 200
                    && r.batches_served > before.batches_served + 50
            })
        },
    );
    let updates = learner(&statuses).unwrap().updates;
    wait_for(
        "the learner to update again",
        Duration::from_secs(60),
        &logs,
        || learner(&statuses).is_some_and(|l| l.updates > updates + 100),
    );
    assert!(
        procs.get("replay").try_wait().unwrap().is_none(),
        "the replay service exited"
    );
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}
