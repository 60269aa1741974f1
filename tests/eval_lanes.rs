//! Greedy evaluation in two lanes (one group of environments rendering while the other is
//! encoded and acted on) drives the same episodes as in one: the same report to the last digit,
//! whether the wave splits evenly or not, and when the last wave is smaller than the others;
//! and every failed episode is counted under how it ended.

use latentdrive::evaluate::Driver;
use latentdrive::progress::Progress;
use latentdrive_common::config::{Config, TrackKind, Weather};
use std::path::PathBuf;

fn report(lanes: usize, envs: usize, episodes: usize) -> latentdrive_actor::eval::EvalReport {
    report_on(TrackKind::RightTurn, lanes, envs, episodes)
}

fn report_on(
    track: TrackKind,
    lanes: usize,
    envs: usize,
    episodes: usize,
) -> latentdrive_actor::eval::EvalReport {
    let mut cfg = Config::default();
    cfg.eval.lanes = lanes;
    cfg.eval.envs = envs;
    let policy = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/policy-best-right-turn");
    Driver::load(&cfg, &policy)
        .and_then(|d| d.evaluate(track, Weather::Clear, episodes, None, &Progress::hidden()))
        .unwrap_or_else(|e| panic!("{e:#}"))
}

#[test]
fn two_lanes_drive_the_episodes_one_lane_drives() {
    // 7 episodes, 5 at a time: waves of 5 (lanes of 3 and 2) and 2 (lanes of 1 and 1).
    let one = report(1, 5, 7);
    let two = report(2, 5, 7);
    assert_eq!(one, two);
    assert_eq!(one.episodes, 7);
    // The shipped policy drives this turn (its regression check asks for more episodes).
    assert!(one.success_rate > 0.5, "{one:?}");
}

#[test]
fn every_failed_episode_is_counted_under_one_kind() {
    // The right-turn policy on a left turn: most of its episodes fail (it drives into the
    // rail); each failure is counted once, under how it ended, and successes under none.
    let r = report_on(TrackKind::LeftTurn, 1, 4, 4);
    let failed = r.outcomes.chars().filter(|&c| c == '0').count();
    assert!(failed >= 1, "{r:?}");
    assert_eq!(r.failures.total(), failed, "{r:?}");
    assert_eq!(
        r.failures.crashes() as f64,
        (r.crash_rate * 4.0).round(),
        "{r:?}"
    );
}
