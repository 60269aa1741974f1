//! The `latentdrive` binary, run as a user would.

use latentdrive_actor::eval::EvalReport;
use latentdrive_common::config::{Config, NetMode};
use latentdrive_common::layout::RunDir;
use latentdrive_common::messages::{EpisodeRecord, LearnerMetrics, read_csv};
use std::path::PathBuf;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_latentdrive"))
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("latentdrive-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn sim_render_writes_rgb_and_label_pngs() {
    let out = temp_dir("render");
    let status = bin()
        .args([
            "sim",
            "render",
            "--track",
            "right-turn",
            "--weather",
            "fog",
            "--seed",
            "3",
        ])
        .args(["--frames", "8", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    for k in 0..8 {
        for kind in ["rgb", "labels"] {
            let p = out.join(format!("{kind}_{k:03}.png"));
            let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(&bytes[1..4], b"PNG");
            // IHDR: width and height 128.
            assert_eq!(&bytes[16..24], &[0, 0, 0, 128, 0, 0, 0, 128]);
        }
    }
    assert!(!out.join("rgb_008.png").exists());
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn sim_bench_prints_one_json_object() {
    let output = bin()
        .args(["sim", "bench", "--envs", "2", "--steps", "20", "--json"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(v["envs"], 2);
    assert!(v["steps_per_sec"].as_f64().unwrap() > 0.0);
    assert!(v["physics_steps_per_sec"].as_f64().unwrap() > v["steps_per_sec"].as_f64().unwrap());
    assert!(v["adapter"].as_str().unwrap().len() > 3);
}

#[test]
fn bad_input_is_a_clear_error_not_a_panic() {
    let output = bin()
        .args(["sim", "render", "--track", "loop", "--out", "/tmp/x"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(
        err.contains("unknown track `loop`") && err.contains("right-turn"),
        "{err}"
    );

    let dir = temp_dir("badconfig");
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[sim]\nspeed = 3\n").unwrap();
    let output = bin()
        .arg("--config")
        .arg(&cfg)
        .args(["sim", "bench", "--steps", "1"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    // The key with its section, and the keys the section has.
    assert!(err.contains("unknown field `sim.speed`"), "{err}");
    assert!(err.contains("`target_speed`"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn help_explains_the_commands() {
    let output = bin().arg("--help").output().unwrap();
    let text = String::from_utf8_lossy(&output.stdout);
    for cmd in ["sim", "demo"] {
        assert!(text.contains(cmd), "{text}");
    }
    let output = bin().args(["sim", "render", "--help"]).output().unwrap();
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(
        text.contains("--weather") && text.contains("--frames"),
        "{text}"
    );
}

#[test]
fn eval_without_a_checkpoint_takes_the_general_driver_and_says_where_it_looked() {
    // Outside the repository there is no models/policy-general: a clear error naming it.
    let dir = temp_dir("eval-default");
    std::fs::create_dir_all(&dir).unwrap();
    let output = bin()
        .current_dir(&dir)
        .args(["eval", "--episodes", "1"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("models/policy-general"), "{stderr}");
    assert!(stderr.contains("--checkpoint"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_of_the_shipped_policy_prints_the_documented_json_and_records_mcap() {
    let dir = temp_dir("eval");
    std::fs::create_dir_all(&dir).unwrap();
    let record = dir.join("drive.mcap");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let output = bin()
        .current_dir(root)
        .args([
            "eval",
            "--checkpoint",
            "models/policy-paper-right-turn",
            "--track",
            "right-turn",
        ])
        .args([
            "--weather",
            "clear",
            "--episodes",
            "2",
            "--json",
            "--strip-frames",
            "4",
            "--strip",
        ])
        .arg(dir.join("strip.png"))
        .arg("--record")
        .arg(&record)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let v: EvalReport = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(
        (v.episodes, v.track.as_str(), v.weather.as_str()),
        (2, "right-turn", "clear")
    );
    for x in [v.own_lane_fraction, v.mean_abs_dsteer, v.mean_return] {
        assert!(x.is_finite(), "{v:?}");
    }
    // The shipped policy drives these two episodes as its regression record says (the first
    // two of the 100 it was measured on: both to the end of the road).
    let regression =
        std::fs::read_to_string(root.join("models/policy-paper-right-turn/regression.toml"))
            .unwrap()
            .parse::<toml::Table>()
            .unwrap();
    let outcomes = regression["measured"]["outcomes"].as_str().unwrap();
    assert_eq!(v.outcomes, outcomes[..2], "{v:?}");
    assert_eq!(v.success_rate, 1.0, "{v:?}");
    // It times itself: both episodes ran their 500 steps, in the seconds it reports.
    let timing: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(timing["env_steps"], 1000, "{timing}");
    let (secs, rate) = (
        timing["wall_seconds"].as_f64().unwrap(),
        timing["env_steps_per_sec"].as_f64().unwrap(),
    );
    assert!(
        secs > 0.0 && (rate * secs - 1000.0).abs() < 1e-6 * 1000.0,
        "{timing}"
    );
    let bytes = std::fs::read(&record).unwrap();
    assert_eq!(&bytes[..8], b"\x89MCAP0\r\n", "an MCAP file");
    assert!(bytes.len() > 100_000, "frames were recorded");
    // The strip: up to 4 columns of 128 px with 2 px gaps; RGB, labels and a 20 px gauge.
    let png = std::fs::read(dir.join("strip.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let width = u32::from_be_bytes(png[16..20].try_into().unwrap());
    let height = u32::from_be_bytes(png[20..24].try_into().unwrap());
    assert_eq!(height, 128 * 2 + 20 + 4);
    assert!(
        (width + 2) % 130 == 0 && (1..=4).contains(&((width + 2) / 130)),
        "{width}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn train_runs_end_to_end_in_one_process_and_fills_the_run_folder() {
    let dir = temp_dir("train");
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("config.toml");
    std::fs::write(
        &cfg,
        format!(
            "[run]\nname = \"clitrain{}\"\ndir = \"{}\"\nmax_steps = 500\n[actor]\nenvs = 2\n[replay]\nmin_size = 100\n[learner]\nbatch_size = 32\ncheckpoint_every = 300\n",
            std::process::id(),
            dir.join("run").display()
        ),
    )
    .unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let output = bin()
        .current_dir(root)
        .arg("--config")
        .arg(&cfg)
        .args(["train", "--in-process", "--eval-episodes", "1"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let run = RunDir::new(dir.join("run"));
    // The final evaluation: one table, printed and kept in the run folder with its figure.
    let finals: Vec<EvalReport> =
        serde_json::from_str(&std::fs::read_to_string(run.final_eval("json")).unwrap()).unwrap();
    assert_eq!(finals.len(), 1, "{finals:?}");
    assert_eq!(
        (
            finals[0].track.as_str(),
            finals[0].episodes,
            finals[0].outcomes.len()
        ),
        ("right-turn", 1, 1)
    );
    let table = std::fs::read_to_string(run.final_eval("md")).unwrap();
    assert!(
        String::from_utf8_lossy(&output.stdout).contains(table.trim()),
        "{table}"
    );
    assert!(run.final_eval("png").exists());
    let episodes: Vec<EpisodeRecord> =
        read_csv(&std::fs::read_to_string(run.episodes()).unwrap()).unwrap();
    assert!(!episodes.is_empty(), "episodes were recorded");
    assert!(
        episodes
            .windows(2)
            .all(|w| w[0].env_steps <= w[1].env_steps)
    );
    let metrics: Vec<LearnerMetrics> =
        read_csv(&std::fs::read_to_string(run.learner_metrics()).unwrap()).unwrap();
    assert!(
        metrics.iter().any(|m| m.updates > 0),
        "the learner wrote metrics: {metrics:?}"
    );
    for plot in ["return", "length", "success", "epsilon", "loss"] {
        assert!(
            run.plots().join(format!("{plot}.png")).exists(),
            "{plot}.png"
        );
    }
    let checkpoint = latentdrive_policy::folder::load(run.root(), &Config::default()).unwrap();
    assert!(checkpoint.state.unwrap().updates > 0);
    // The configuration is saved with the run as given, not with the roles' wiring.
    let saved = Config::load(&run.config()).unwrap();
    assert_eq!(saved.run.max_steps, 500);
    assert!(saved.net.connect.is_empty(), "{:?}", saved.net);
    // The roles join through the embedded router as peers that listen on loopback, so that
    // gossip links them directly (the replay service's batches skip the router's process).
    let roles = Config::load(&run.logs().join("roles.toml")).unwrap();
    assert_eq!(roles.net.mode, NetMode::Peer);
    assert_eq!(roles.net.connect.len(), 1, "{:?}", roles.net);
    assert_eq!(roles.net.listen, ["tcp/127.0.0.1:0"], "{:?}", roles.net);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn status_of_an_absent_router_answers_unhealthy_within_its_timeout() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut child = bin()
        .args(["status", "--role", "replay", "--timeout", "1"])
        .arg("--connect")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("`latentdrive status` did not give up within 20 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    assert_eq!(status.code(), Some(1));
}

#[test]
fn a_closed_stdout_ends_a_print_only_command_quietly_not_with_a_panic() {
    // `latentdrive sim bench | head -0`: the reader is gone before the first line is written.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let output = bin()
        .args(["sim", "bench", "--envs", "1", "--steps", "2", "--json"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(!err.contains("error:"), "{err}");
    assert_eq!(output.status.code(), Some(0), "{err}");
}
