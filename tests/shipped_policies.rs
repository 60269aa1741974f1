//! Every shipped policy drives the episodes it was measured on as it did then. Its folder's
//! `regression.toml` holds the outcome of each of the 100 greedy evaluation episodes it was
//! measured on (`latentdrive eval … --episodes 100 --json`, field `outcomes`; episode `k` on
//! track seed `eval.seed + k`); CI drives the first 16 again and compares them episode by
//! episode.
//!
//! The evaluation is deterministic on a machine, so the check is exact but for one episode:
//! across CPUs the camera's software rasterizer and the matrix kernels pick different SIMD
//! paths (AVX2 or AVX-512), whose f32 rounding can flip one marginal action and with it one
//! marginal episode's end. Two episodes that differ fail (so does, with them, a success count
//! two below the record's). Because the comparison is episode by episode, the record's 100-episode figure is
//! tied to the model and the world CI drives: a record of another model, another world or
//! another evaluation seed differs in many of the first 16.

mod shipped;

use latentdrive::evaluate::Driver;
use latentdrive::progress::Progress;
use latentdrive_common::config::{Config, TrackKind, Weather};
use latentdrive_policy::{NetShape, PolicyState, QNetwork, folder};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// `models/policy-*/regression.toml`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Regression {
    /// The cell CI evaluates.
    track: TrackKind,
    weather: Weather,
    /// Episodes CI drives: the first of the measured ones.
    episodes: usize,
    measured: Measured,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Measured {
    /// `1` success, `0` failure, episode by episode, as `eval --json` writes them.
    outcomes: String,
    date: String,
    /// The command that measured them.
    command: String,
}

/// Episodes in which a re-run may differ from the record (see the module's comment).
const DRIFT: usize = 1;

impl Measured {
    fn successes(&self) -> usize {
        self.outcomes.chars().filter(|c| *c == '1').count()
    }
}

fn shipped_policies() -> Vec<PathBuf> {
    shipped::model_folders("policy-")
}

fn regression(policy: &Path) -> Regression {
    let path = policy.join("regression.toml");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: every shipped policy needs one ({e})", path.display()));
    toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The outcomes of the first `r.episodes` evaluation episodes of `policy`.
fn outcomes(policy: &Path, r: &Regression) -> String {
    Driver::load(&Config::default(), policy)
        .and_then(|d| d.evaluate(r.track, r.weather, r.episodes, None, &Progress::hidden()))
        .unwrap_or_else(|e| panic!("{}: {e:#}", policy.display()))
        .outcomes
}

/// Episodes in which `run` differs from the record's first ones.
fn differences(run: &str, record: &str) -> usize {
    run.chars()
        .zip(record.chars())
        .filter(|(a, b)| a != b)
        .count()
}

#[test]
fn every_record_is_whole() {
    let policies = shipped_policies();
    assert!(policies.len() >= 3, "{policies:?}");
    for policy in &policies {
        let r = regression(policy);
        let m = &r.measured;
        assert!(!m.date.is_empty() && m.command.contains("--episodes 100"));
        assert_eq!(m.outcomes.len(), 100, "{}", policy.display());
        assert!(m.outcomes.chars().all(|c| c == '0' || c == '1'));
        assert!(r.episodes >= 16 && r.episodes <= m.outcomes.len());
    }
}

#[test]
fn every_shipped_policy_drives_its_recorded_episodes() {
    for policy in shipped_policies() {
        let r = regression(&policy);
        let record = &r.measured.outcomes[..r.episodes];
        let run = outcomes(&policy, &r);
        let (now, then) = (successes(&run), successes(record));
        println!(
            "{}: {} / {}: {run} ({now} of {}), recorded {record} ({then}; {} of 100 on {})",
            policy.display(),
            r.track,
            r.weather,
            r.episodes,
            r.measured.successes(),
            r.measured.date
        );
        assert_eq!(run.len(), r.episodes);
        assert!(
            differences(&run, record) <= DRIFT,
            "{}: drove {run} on {} / {}, recorded {record}",
            policy.display(),
            r.track,
            r.weather
        );
    }
}

fn successes(outcomes: &str) -> usize {
    outcomes.chars().filter(|c| *c == '1').count()
}

#[test]
fn the_check_tells_a_drifted_episode_from_a_regression() {
    assert_eq!(differences("1101", "1111"), 1);
    assert_eq!(differences("0111", "1110"), 2);
    assert_eq!(differences("111", "111"), 0);
}

#[test]
fn a_policy_that_drives_into_walls_fails_the_check() {
    let dir = std::env::temp_dir().join(format!("latentdrive-wall-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // The shipped paper policy's configuration and encoder, with untrained weights.
    let shipped = shipped::models_dir().join("policy-paper-right-turn");
    let cfg = Config::load(&shipped.join("config.toml")).unwrap();
    let untrained = QNetwork::new(&NetShape::paper(3).unwrap(), &Default::default()).to_bytes();
    let state = PolicyState {
        updates: 0,
        weights_version: 0,
        env_steps: 0,
        t_ms: 0,
    };
    folder::save(&dir, &untrained, &cfg, &state).unwrap();
    let r = regression(&shipped);
    let run = outcomes(&dir, &r);
    let record = &r.measured.outcomes[..r.episodes];
    assert!(
        differences(&run, record) > DRIFT,
        "untrained weights drive {run}, recorded {record}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
