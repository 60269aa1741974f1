//! The `latentdrive` binary, run as a user would.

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
    assert!(err.contains("unknown field `speed`"), "{err}");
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
