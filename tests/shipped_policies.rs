//! Every shipped policy under `models/` keeps the success rate it was measured at: CI drives it
//! greedily on fixed evaluation seeds and fails if it succeeds less often than the threshold
//! written beside it, in its folder's `regression.toml`. A policy that drives into every wall
//! fails the same check (tested below with random weights).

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
    /// Episodes, on evaluation seeds `eval.seed`, `eval.seed + 1`, …
    episodes: usize,
    /// CI fails below this success rate; it must be [`threshold`] of `measured`.
    min_success_rate: f64,
    /// The measurement the threshold comes from.
    measured: Measured,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Measured {
    episodes: usize,
    successes: usize,
    /// Successes in the first `episodes` of [`Regression`] (the ones CI drives).
    ci_successes: usize,
    date: String,
}

/// The success rate a check of `n` episodes may not fall below: the successes `n` episodes
/// would give at the measured rate (smoothed by one success and one failure, so that 100 % does
/// not leave zero margin), less 2.33 standard deviations of a binomial count (one-sided 99 %),
/// rounded down to whole episodes.
fn threshold(m: &Measured, n: usize) -> f64 {
    let p = (m.successes as f64 + 1.0) / (m.episodes as f64 + 2.0);
    let n = n as f64;
    let count = n * p - 2.33 * (n * p * (1.0 - p)).sqrt();
    count.floor().max(0.0) / n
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

fn success_rate(policy: &Path, r: &Regression) -> f64 {
    Driver::load(&Config::default(), policy)
        .and_then(|d| d.evaluate(r.track, r.weather, r.episodes, None, &Progress::hidden()))
        .unwrap_or_else(|e| panic!("{}: {e:#}", policy.display()))
        .success_rate
}

#[test]
fn thresholds_follow_from_the_measurements() {
    let m = |successes, ci| Measured {
        episodes: 100,
        successes,
        ci_successes: ci,
        date: String::new(),
    };
    // 100 and 99 of 100 allow two misses in 16, 91 of 100 five.
    assert_eq!(threshold(&m(100, 16), 16), 14.0 / 16.0);
    assert_eq!(threshold(&m(99, 16), 16), 14.0 / 16.0);
    assert_eq!(threshold(&m(91, 14), 16), 11.0 / 16.0);
    let policies = shipped_policies();
    assert!(policies.len() >= 3, "{policies:?}");
    for policy in &policies {
        let r = regression(policy);
        assert!(!r.measured.date.is_empty());
        assert_eq!(
            r.min_success_rate,
            threshold(&r.measured, r.episodes),
            "{}: the threshold is not the measurement's",
            policy.display()
        );
        // The episodes CI drives passed the threshold when it was set.
        assert!(r.measured.ci_successes as f64 / r.episodes as f64 >= r.min_success_rate);
    }
}

#[test]
fn every_shipped_policy_keeps_its_success_rate() {
    for policy in shipped_policies() {
        let r = regression(&policy);
        let rate = success_rate(&policy, &r);
        println!(
            "{}: {} / {}, {} episodes: success {:.3} (threshold {:.3}, measured {}/{} on {})",
            policy.display(),
            r.track,
            r.weather,
            r.episodes,
            rate,
            r.min_success_rate,
            r.measured.ci_successes,
            r.episodes,
            r.measured.date
        );
        assert!(
            rate >= r.min_success_rate,
            "{}: success {rate} on {} / {}, below its threshold {}",
            policy.display(),
            r.track,
            r.weather,
            r.min_success_rate
        );
    }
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
    let rate = success_rate(&dir, &r);
    assert!(
        rate < r.min_success_rate,
        "untrained weights pass with {rate}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
