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

    // At least once (the default), nothing was lost and nothing taken twice: across two kills
    // of the replay service and the router's return, every transition the actor made was
    // accepted exactly once (the replay service's count survives its restarts).
    procs.terminate("actor0", Duration::from_secs(20));
    wait_for(
        "every transition actor 0 made to be accepted, once",
        Duration::from_secs(30),
        &logs,
        || {
            let made = actor(&statuses, 0).map_or(0, |a| a.transitions_sent);
            made > 0 && replay(&statuses).is_some_and(|r| r.env_steps == made)
        },
    );
    let a = actor(&statuses, 0).unwrap();
    assert_eq!(
        (a.dropped_batches, a.unacked_batches),
        (0, 0),
        "actor 0: {a:?}"
    );
    assert!(a.resends >= 2, "went back after each restart: {a:?}");
    eprintln!(
        "at least once: {} transitions made and accepted, {} resends",
        a.transitions_sent, a.resends
    );
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}

/// One run on loopback: its folder, configuration and logs, a zenoh router in this process
/// collecting its statuses, and its roles as child processes that die with the test. (Bind
/// `router` when taking it apart: a field left to `..` is dropped at once.)
struct Loop {
    dir: std::path::PathBuf,
    config: std::path::PathBuf,
    logs: std::path::PathBuf,
    run: String,
    statuses: Statuses,
    router: Router,
    procs: Procs,
}

/// The replay service, the learner and actor 0, by their process names.
const ROLES: &[&str] = &["replay", "learner", "actor0"];

/// Sets up run `name` (its configuration's text changed by `edit`), starts the router and
/// then `roles` (of [`ROLES`]).
fn start_loop(name: &str, edit: impl FnOnce(String) -> String, roles: &[&str]) -> Loop {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (dir, config, run) = setup(name, &endpoint, "");
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(&config, edit(text)).unwrap();
    let logs = dir.join("logs");
    let statuses = Statuses::default();
    let router = Router::start(&endpoint, &run, statuses.clone());
    let mut procs = Procs(Vec::new());
    for &role in roles {
        let args: &[&str] = match role {
            "replay" => &["replay"],
            "learner" => &["learner"],
            "actor0" => &["actor", "--id", "0"],
            other => panic!("no role {other}"),
        };
        procs.spawn(role, &config, args, &logs);
    }
    Loop {
        dir,
        config,
        logs,
        run,
        statuses,
        router,
        procs,
    }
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
    let Loop {
        dir,
        logs,
        statuses,
        router: _router,
        mut procs,
        ..
    } = start_loop("frozen", |c| c, ROLES);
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

/// Writes zeros to `path` until the file system is full; returns the bytes written.
fn fill(path: &std::path::Path) -> u64 {
    use std::io::Write;
    let mut f = std::fs::File::create(path).unwrap();
    let chunk = vec![0u8; 64 << 10];
    let mut written = 0;
    while let Ok(n) = f.write(&chunk) {
        if n == 0 {
            break;
        }
        written += n as u64;
    }
    let _ = f.sync_all();
    written
}

/// Copies the replay service's files from `from` to `to` (the service frozen meanwhile, so
/// that they are what a crash would leave) and recovers a table from them.
fn recover_copy(
    pid: u32,
    from: &std::path::Path,
    to: &std::path::Path,
) -> (
    latentdrive_replay::table::Table,
    latentdrive_replay::persist::Meta,
) {
    use latentdrive_replay::persist::{Durable, SNAPSHOT_FILE, WAL_FILE, WAL_PREV_FILE};
    let _ = std::fs::remove_dir_all(to);
    std::fs::create_dir_all(to).unwrap();
    signal(pid, "-STOP");
    for f in [SNAPSHOT_FILE, WAL_PREV_FILE, WAL_FILE] {
        if from.join(f).exists() {
            std::fs::copy(from.join(f), to.join(f)).unwrap();
        }
    }
    signal(pid, "-CONT");
    let cfg = latentdrive_common::config::ReplayConfig {
        capacity: 1000,
        ..Default::default()
    };
    let (_, table, meta) = Durable::open(to, cfg)
        .unwrap_or_else(|e| panic!("what the full disk holds does not recover: {e}"));
    (table, meta)
}

#[test]
fn a_full_disk_under_the_replay_service_is_reported_serving_goes_on_and_durability_returns() {
    let Loop {
        dir,
        config,
        logs,
        statuses,
        router: _router,
        mut procs,
        ..
    } = start_loop("diskfull", |c| c, &["learner", "actor0"]);
    // The replay service in a mount namespace of its own, its folder an 8 MB tmpfs.
    let table_dir = dir.join("replay");
    std::fs::create_dir_all(&table_dir).unwrap();
    let mut cmd = std::process::Command::new("unshare");
    // Root needs only a mount namespace; anyone else a user namespace too.
    let root = std::process::Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| o.stdout.starts_with(b"0\n"));
    cmd.arg(if root { "-m" } else { "-Urm" })
        .arg("sh")
        .arg("-c")
        .arg(r#"mount -t tmpfs -o size=8m tmpfs "$1" && exec "$2" --config "$3" replay"#)
        .arg("sh")
        .arg(&table_dir)
        .arg(env!("CARGO_BIN_EXE_latentdrive"))
        .arg(&config);
    procs.spawn_command("replay", cmd, &logs);
    wait_for(
        "500 accepted transitions and a snapshot",
        Duration::from_secs(150),
        &logs,
        || replay(&statuses).is_some_and(|r| r.env_steps >= 500 && r.snapshots.taken >= 1),
    );
    let pid = procs.get("replay").id();
    // The service's view of its folder (its mount namespace's).
    let inside = std::path::PathBuf::from(format!("/proc/{pid}/root")).join(
        table_dir
            .strip_prefix("/")
            .expect("an absolute temporary folder"),
    );
    let filler = inside.join("filler");
    let filled = fill(&filler);
    assert!(filled > 1 << 20, "only {filled} bytes filled the tmpfs");

    wait_for(
        "the replay service to report accepted batches not on disk",
        Duration::from_secs(30),
        &logs,
        || replay(&statuses).is_some_and(|r| r.snapshots.unlogged_batches > 0),
    );
    let full = replay(&statuses).unwrap();
    let error = full.snapshots.last_error.clone().unwrap_or_default();
    assert!(error.contains("No space left"), "last error: {error:?}");
    // Serving and learning go on meanwhile.
    let updates = learner(&statuses).unwrap().updates;
    wait_for(
        "inserts, samples and updates to go on while the disk is full",
        Duration::from_secs(60),
        &logs,
        || {
            replay(&statuses).is_some_and(|r| {
                r.env_steps > full.env_steps + 200
                    && r.batches_served > full.batches_served + 20
                    && r.snapshots.unlogged_batches > full.snapshots.unlogged_batches
            }) && learner(&statuses).is_some_and(|l| l.updates > updates + 20)
        },
    );
    // What is on the full disk is whole: it recovers, to at least what was durable before.
    let copy = dir.join("copy");
    let (table, meta) = recover_copy(pid, &inside, &copy);
    let durable_before = full.env_steps - 16 * full.snapshots.unlogged_batches;
    assert!(
        meta.accepted_transitions >= durable_before.min(1000) && !table.is_empty(),
        "recovered {} accepted ({} held) from the full disk; {} were durable",
        meta.accepted_transitions,
        table.len(),
        durable_before
    );

    // Space returns: a snapshot holds everything again, and the log is appended to again.
    std::fs::remove_file(&filler).unwrap();
    let taken = full.snapshots.taken;
    wait_for(
        "durability to return once space is back",
        Duration::from_secs(30),
        &logs,
        || {
            replay(&statuses).is_some_and(|r| {
                r.snapshots.unlogged_batches == 0
                    && r.snapshots.last_error.is_none()
                    && r.snapshots.taken > taken
            })
        },
    );
    let back = replay(&statuses).unwrap();
    std::thread::sleep(Duration::from_secs(1));
    let (_, meta) = recover_copy(pid, &inside, &copy);
    eprintln!(
        "disk full: {} batches not on disk at most, {} snapshot failures; served {} → {} batches meanwhile; {} accepted recover after space returned",
        back.snapshots
            .unlogged_batches
            .max(full.snapshots.unlogged_batches),
        back.snapshots.failed,
        full.batches_served,
        back.batches_served,
        meta.accepted_transitions
    );
    assert!(
        meta.accepted_transitions >= back.env_steps,
        "after space returned the service reported {} accepted and all durable; {} recover",
        back.env_steps,
        meta.accepted_transitions
    );
    assert!(
        procs.get("replay").try_wait().unwrap().is_none(),
        "the replay service exited"
    );
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_learner_killed_mid_run_resumes_from_its_checkpoint_and_no_actor_goes_back() {
    // A rate limiter that holds the actors back within 100 inserts of the learner's last
    // sample (32 samples per insert), and checkpoints every 400 updates.
    let edit = |c: String| {
        c.replace(
            "samples_per_insert = 0.0",
            "samples_per_insert = 32.0\nrate_tolerance = 100.0",
        )
        .replace("checkpoint_every = 1000", "checkpoint_every = 400")
    };
    let Loop {
        dir,
        config,
        logs,
        statuses,
        router: _router,
        mut procs,
        ..
    } = start_loop("learner-kill", edit, ROLES);
    wait_for(
        "the learner to pass 1 000 updates",
        Duration::from_secs(150),
        &logs,
        || learner(&statuses).is_some_and(|l| l.updates > 1000 && l.checkpoints >= 2),
    );
    let last_checkpoint = learner(&statuses).unwrap().updates / 400 * 400;
    let (mut version, mut epsilon) = {
        let a = actor(&statuses, 0).unwrap();
        (a.policy_version, a.epsilon)
    };
    procs.get("learner").kill().unwrap();
    let _ = procs.get("learner").wait();
    statuses.lock().unwrap().remove("status/learner/0");
    // Without a learner the limiter holds the actor back: wait until it does.
    wait_for(
        "the rate limiter to hold inserts back",
        Duration::from_secs(60),
        &logs,
        || replay(&statuses).is_some_and(|r| r.insert_blocked),
    );
    let restarted = std::time::Instant::now();
    procs.spawn("learner-again", &config, &["learner", "--resume"], &logs);
    // Every actor status until then: its weights version and ε never go back.
    let (mut first, mut reported) = (None, Duration::ZERO);
    let deadline = restarted + Duration::from_secs(90);
    while std::time::Instant::now() < deadline {
        if let Some(a) = actor(&statuses, 0) {
            assert!(
                a.policy_version >= version,
                "the actor's weights went back from version {version} to {}",
                a.policy_version
            );
            assert!(
                a.epsilon <= epsilon,
                "ε went back up: {epsilon} → {}",
                a.epsilon
            );
            (version, epsilon) = (a.policy_version, a.epsilon);
        }
        if let Some(l) = learner(&statuses) {
            if first.is_none() {
                reported = restarted.elapsed();
            }
            if l.updates > *first.get_or_insert(l.updates) {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let updating = restarted.elapsed();
    let first = first.expect("the restarted learner reported");
    assert!(
        first >= last_checkpoint,
        "the restarted learner began at {first} updates; its last checkpoint was {last_checkpoint}"
    );
    assert!(
        learner(&statuses).is_some_and(|l| l.updates > first),
        "no new update within 90 s of the restart"
    );
    eprintln!(
        "learner restart: first status {:.1} s after the restart at {first} updates (last checkpoint {last_checkpoint}), updating by {:.1} s",
        reported.as_secs_f64(),
        updating.as_secs_f64()
    );
    // The limiter let go, the run goes on, and versions keep following updates.
    let steps = replay(&statuses).unwrap().env_steps;
    wait_for(
        "inserts and updates to go on after the restart",
        Duration::from_secs(60),
        &logs,
        || {
            replay(&statuses).is_some_and(|r| r.env_steps > steps + 200)
                && learner(&statuses).is_some_and(|l| l.updates > first + 600)
        },
    );
    let l = learner(&statuses).unwrap();
    assert_eq!(l.weights_version, l.updates / 256, "{l:?}");
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_frozen_actor_or_learner_stalls_nobody_is_noticed_and_thaws_without_a_restart() {
    let Loop {
        dir,
        logs,
        run,
        statuses,
        router,
        mut procs,
        ..
    } = start_loop("frozen-roles", |c| c, ROLES);
    wait_for(
        "the learner to update",
        Duration::from_secs(150),
        &logs,
        || learner(&statuses).is_some_and(|l| l.updates > 100),
    );
    let alive = format!("latentdrive/{run}/alive/**");
    assert_eq!(router.tokens(&alive), 3);
    for frozen in ["actor0", "learner"] {
        let others: Vec<&str> = ["replay", "learner", "actor0"]
            .into_iter()
            .filter(|n| *n != frozen)
            .collect();
        let pids: Vec<u32> = others.iter().map(|n| procs.get(n).id()).collect();
        let rss_before: Vec<u64> = pids.iter().map(|&p| rss_bytes(p)).collect();
        let pid = procs.get(frozen).id();
        let t0 = replay(&statuses).unwrap().t_ms;
        signal(pid, "-STOP");
        // Past the 2 s lease, its liveliness token goes: the others see it gone.
        wait_for(
            &format!("the frozen {frozen} to be noticed (its token gone)"),
            Duration::from_secs(15),
            &logs,
            || router.tokens(&alive) == 2,
        );
        // For 8 s the replay service's status stays fresh: it is published about once a
        // second, and a frozen peer must not hold the serving loop (sample replies go out on a
        // thread of their own). Its age as this test's router last heard it, read every
        // 100 ms: at most the period plus 2 s late, plus slack for a busy test machine.
        let mut oldest = 0u64;
        let watch = std::time::Instant::now();
        while watch.elapsed() < Duration::from_secs(8) {
            let now = latentdrive_common::net::unix_ms();
            if let Some(r) = replay(&statuses) {
                oldest = oldest.max(now.saturating_sub(r.t_ms));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        eprintln!("{frozen} frozen: the replay service's status at most {oldest} ms old");
        assert!(
            oldest <= 4_000,
            "the replay service's status was {oldest} ms old while {frozen} was frozen"
        );
        // The others report on while it stays frozen.
        let other = if frozen == "actor0" {
            "learner"
        } else {
            "actor"
        };
        wait_for(
            &format!("the replay service and the {other} to report while {frozen} is frozen"),
            Duration::from_secs(20),
            &logs,
            || {
                let fresh = |t: u64| t > t0 + 8_000;
                replay(&statuses).is_some_and(|r| fresh(r.t_ms))
                    && if frozen == "actor0" {
                        learner(&statuses).is_some_and(|l| fresh(l.t_ms))
                    } else {
                        actor(&statuses, 0).is_some_and(|a| fresh(a.t_ms))
                    }
            },
        );
        let r = replay(&statuses).unwrap();
        if frozen != "actor0" {
            // The actor goes on acting and the replay service on accepting.
            assert!(
                r.waiting_queries <= 64,
                "{} queries pile up",
                r.waiting_queries
            );
        }
        for ((name, &p), b) in others.iter().zip(&pids).zip(&rss_before) {
            let d = rss_bytes(p);
            assert!(
                d < b + (256 << 20),
                "{name}: resident memory {b} → {d} bytes while {frozen} was frozen"
            );
        }
        let (steps, updates) = (r.env_steps, learner(&statuses).unwrap().updates);
        signal(pid, "-CONT");
        wait_for(
            &format!("the run to go on after {frozen} thaws"),
            Duration::from_secs(60),
            &logs,
            || {
                router.tokens(&alive) == 3
                    && replay(&statuses).is_some_and(|r| r.env_steps > steps + 200)
                    && learner(&statuses).is_some_and(|l| l.updates > updates + 100)
            },
        );
    }
    for name in ["replay", "learner", "actor0"] {
        assert!(
            procs.get(name).try_wait().unwrap().is_none(),
            "{name} exited"
        );
    }
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A transition of actor `actor` that decodes (zeros, action 0, one-step).
fn plain_transition(actor: u32) -> latentdrive_common::transition::Transition {
    let mut t = latentdrive_common::transition::Transition::zeroed();
    t.actor = actor;
    t.bootstrap_steps = 1;
    t
}

#[test]
fn hostile_messages_on_every_key_are_counted_by_reason_and_learning_goes_on() {
    use latentdrive_common::wire::{self, Message, PriorityUpdate, SampleRequest};
    use zenoh::Wait;
    let Loop {
        dir,
        config,
        logs,
        run,
        statuses,
        router,
        mut procs,
    } = start_loop("hostile", |c| c, ROLES);
    wait_for(
        "the learner to update and the actor to have weights",
        Duration::from_secs(150),
        &logs,
        || {
            learner(&statuses).is_some_and(|l| l.updates > 300)
                && actor(&statuses, 0).is_some_and(|a| a.policy_version >= 1)
        },
    );
    let key = |k: &str| format!("latentdrive/{run}/{k}");
    let put = |k: &str, bytes: Vec<u8>| router.session.put(key(k), bytes).wait().unwrap();
    let before = replay(&statuses).unwrap();
    let weights_rejected = actor(&statuses, 0).unwrap().rejected_weights;
    let valid = wire::encode_transitions(0, 1, &[plain_transition(0)]);
    let mut wrong_version = valid.clone();
    wrong_version[4..6].copy_from_slice(&99u16.to_le_bytes());
    // A header whose payload is only a count, of 100 000 transitions.
    let mut too_many = valid[..wire::HEADER_BYTES].to_vec();
    too_many[wire::HEADER_BYTES - 4..].copy_from_slice(&4u32.to_le_bytes());
    too_many.extend_from_slice(&100_000u32.to_le_bytes());
    let mut non_finite = plain_transition(0);
    non_finite.reward = f32::NAN;
    let mut oversized = valid.clone();
    oversized.resize(65 << 20, 0);
    // A batch the replay service already has (the actor's last one, sent again).
    let replayed =
        wire::encode_transitions(0, before.actors[&0].last_sequence, &[plain_transition(0)]);
    let rounds = 5;
    for _ in 0..rounds {
        put("transitions/0", b"garbage".to_vec());
        put("transitions/0", valid[..valid.len() / 2].to_vec());
        put("transitions/0", wrong_version.clone());
        put("transitions/0", too_many.clone());
        put(
            "transitions/0",
            wire::encode_transitions(0, 2, std::slice::from_ref(&non_finite)),
        );
        // Another actor's transitions on actor 0's key.
        put(
            "transitions/0",
            wire::encode_transitions(0, 3, &[plain_transition(7)]),
        );
        put("transitions/0", replayed.clone());
        put("priorities", b"\xff\xfe".to_vec());
        put(
            "priorities",
            wire::encode(
                0,
                0,
                &Message::SampleRequest(SampleRequest {
                    request_id: 1,
                    batch_size: 9,
                }),
            ),
        );
        put("weights", b"not weights".to_vec());
        put(
            "weights",
            wire::encode(
                0,
                0,
                &Message::Priorities(PriorityUpdate {
                    updates: vec![(1, 0.5)],
                }),
            ),
        );
        put("replay/flow", b"{not json".to_vec());
        put("replay/acks", b"not acks".to_vec());
        put(
            "replay/acks",
            wire::encode(0, 0, &Message::Priorities(PriorityUpdate::default())),
        );
        let _ = router
            .session
            .get(key("replay/sample"))
            .payload(b"??".to_vec())
            .timeout(Duration::from_millis(200))
            .wait()
            .map(|r| {
                while r
                    .recv_timeout(Duration::from_millis(300))
                    .ok()
                    .flatten()
                    .is_some()
                {}
            });
    }
    // (Block: zenoh drops a large message rather than queue it, by default.)
    router
        .session
        .put(key("transitions/0"), oversized)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
    let want: &[(&str, u64)] = &[
        ("too_short", rounds),
        ("length_mismatch", rounds),
        ("unsupported_version", rounds),
        ("too_many_items", rounds),
        ("non_finite", rounds),
        ("actor_mismatch", rounds),
        ("wrong_kind", rounds),
        ("too_large", 1),
    ];
    let counted = |r: &latentdrive_common::status::ReplayStatus, reason: &str| {
        r.rejected
            .rejected_by_reason
            .get(reason)
            .copied()
            .unwrap_or(0)
            - before
                .rejected
                .rejected_by_reason
                .get(reason)
                .copied()
                .unwrap_or(0)
    };
    let all_counted = || {
        replay(&statuses).is_some_and(|r| {
            want.iter().all(|(reason, n)| counted(&r, reason) >= *n)
                && r.actors[&0].duplicates >= before.actors[&0].duplicates + rounds
        }) && actor(&statuses, 0).is_some_and(|a| {
            a.rejected_weights >= weights_rejected + 2 * rounds
                && a.rejected_flow >= rounds
                && a.rejected_acks >= 2 * rounds
        })
    };
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while !all_counted() && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
    }
    let (r, a) = (replay(&statuses).unwrap(), actor(&statuses, 0).unwrap());
    assert!(
        all_counted(),
        "counted {:?} (all: {:?}); duplicates {} → {}; rejected weights {weights_rejected} → {}, flow {}, acks {}",
        want.iter()
            .map(|(k, _)| (k, counted(&r, k)))
            .collect::<Vec<_>>(),
        r.rejected.rejected_by_reason,
        before.actors[&0].duplicates,
        r.actors[&0].duplicates,
        a.rejected_weights,
        a.rejected_flow,
        a.rejected_acks
    );
    let r = replay(&statuses).unwrap();
    eprintln!("rejected by reason: {:?}", r.rejected.rejected_by_reason);
    // Nothing hostile entered the table: the actor's record shows no foreign actor, no gap.
    assert!(!r.actors.contains_key(&7), "{:?}", r.actors.keys());
    assert_eq!(r.actors[&0].gaps, before.actors[&0].gaps);
    // Learning goes on, and nobody died.
    let (updates, steps) = (learner(&statuses).unwrap().updates, r.env_steps);
    wait_for(
        "updates and inserts to go on after the hostile messages",
        Duration::from_secs(60),
        &logs,
        || {
            learner(&statuses).is_some_and(|l| l.updates > updates + 200)
                && replay(&statuses).is_some_and(|r| r.env_steps > steps + 200)
        },
    );

    // Hostile status messages and episode summaries while a monitor watches the run: counted
    // (by the monitor, and by this test's own collector), never shown. (Last: from here on the
    // collector counts instead of failing on what does not read.)
    router
        .hostile
        .store(true, std::sync::atomic::Ordering::SeqCst);
    let monitor = std::thread::spawn(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_latentdrive"))
            .arg("--config")
            .arg(&config)
            .args(["monitor", "--once-after", "8", "--json"])
            .output()
            .unwrap()
    });
    std::thread::sleep(Duration::from_secs(4));
    let learner_status =
        serde_json::to_vec(&latentdrive_common::status::LearnerStatus::new("0")).unwrap();
    for _ in 0..rounds {
        put("status/replay/0", b"garbage".to_vec());
        put(
            "status/learner/0",
            br#"{"v": 99, "role": "learner", "updates": 1}"#.to_vec(),
        );
        // A learner's status on the actor's key.
        put("status/actor/0", learner_status.clone());
        put("episodes/0", b"{not an episode".to_vec());
    }
    let out = monitor.join().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: Snapshot = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        seen.rejected >= 3 * rounds && seen.rejected_episodes >= rounds,
        "{seen:?}"
    );
    assert!(
        router.refused.load(std::sync::atomic::Ordering::SeqCst) >= 3 * rounds,
        "the collector saw {} refused statuses",
        router.refused.load(std::sync::atomic::Ordering::SeqCst)
    );
    // What it shows are the roles' own statuses.
    assert_eq!((seen.replay.len(), seen.learner.len()), (1, 1), "{seen:?}");
    assert_eq!(
        seen.actors.iter().map(|a| a.id).collect::<Vec<_>>(),
        [0],
        "{seen:?}"
    );
    for name in ["replay", "learner", "actor0"] {
        assert!(
            procs.get(name).try_wait().unwrap().is_none(),
            "{name} exited"
        );
    }
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}
