//! `latentdrive scaling`: the wall-clock to 95 % training success predicted for 1 to 64 actor
//! processes, each point computed from measured figures: the replay-ratio study's environment
//! steps to 95 % at each ratio (`config/plans/replay-ratio.toml`), one actor process's env
//! steps/s and the learner's updates/s alone (`bench loop`'s parts), and the rate limiter's
//! setting. Real multi-actor runs, measured, are marked beside the prediction.
//!
//! The model, for K actor processes of `a` env steps/s each and a learner of `U` updates/s of
//! `B` transitions:
//! - a fixed ratio `r` (`samples_per_insert`): the cluster runs at `min(K·a, U·B/r)` env steps/s
//!   and needs the study's steps at `r`;
//! - the flat-out mode `[lo, hi]`: the learner samples as fast as it can, so the ratio is
//!   `U·B/(K·a)` held between `lo` and `hi`, the cluster runs at `min(K·a, U·B/lo)` and needs
//!   the study's steps at that ratio (interpolated between the measured ratios in log-ratio;
//!   outside them, the nearest measured one, flagged).

use crate::experiment::{self, Plan, RunResult};
use anyhow::{Context, Result};
use latentdrive_common::config::Config;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Measured figures of one machine, kept as a file beside the study (every figure with the
/// command that gave it, in `docs/scaling.md`).
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Rates {
    /// When and where they were measured.
    pub date: String,
    pub machine: String,
    /// One actor process alone (`bench loop` parts: `actors_env_steps_per_sec` at 1 actor).
    pub actor_env_steps_per_sec: f64,
    /// The learner alone (`bench loop` parts: `learner_updates_per_sec`).
    pub learner_updates_per_sec: f64,
    /// Transitions per update.
    pub batch: usize,
    /// The flat-out setting predicted (`replay.samples_per_insert_bounds`).
    pub bounds: [f64; 2],
    /// Real multi-actor runs on that machine, marked on the figure.
    #[serde(default)]
    pub runs: Vec<RealRun>,
}

/// One measured run with several actors.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RealRun {
    pub label: String,
    pub actors: usize,
    /// Accepted transitions per second, all actors.
    pub env_steps_per_sec: f64,
    /// The samples per insert it held.
    pub samples_per_insert: f64,
}

/// The study's steps to 95 % at one ratio: the mean over the seeds that reached it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StudyPoint {
    pub samples_per_insert: f64,
    pub steps_to_95: Option<f64>,
    pub seeds: usize,
    pub reached: usize,
}

/// What sets the pace at a point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Bound {
    /// The actors; the learner is held at the upper ratio and idles part of the time.
    ActorsLearnerCapped,
    /// The actors; the learner runs flat out at a ratio inside the bounds.
    ActorsLearnerFlatOut,
    /// The learner: the ratio is at its lower bound and the actors wait.
    Learner,
}

impl Bound {
    fn label(self) -> &'static str {
        match self {
            Bound::ActorsLearnerCapped => "actors set the pace (learner capped at the upper ratio)",
            Bound::ActorsLearnerFlatOut => "actors set the pace (learner flat out)",
            Bound::Learner => "the learner sets the pace (ratio at its lower bound)",
        }
    }

    /// The table's words: who sets the pace, and what the other does.
    pub fn short(self) -> &'static str {
        match self {
            Bound::ActorsLearnerCapped => "actors (learner held at the upper ratio)",
            Bound::ActorsLearnerFlatOut => "actors (learner flat out)",
            Bound::Learner => "learner (actors wait at the lower ratio)",
        }
    }
}

/// One predicted point.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Prediction {
    pub actors: usize,
    pub samples_per_insert: f64,
    pub env_steps_per_sec: f64,
    pub steps_to_95: f64,
    /// The ratio lies outside the study's: its steps are the nearest measured ratio's.
    pub extrapolated: bool,
    pub minutes_to_95: f64,
    pub bound: Bound,
}

/// The study's steps to 95 % at `ratio`: interpolated in log-ratio between the measured ratios
/// that reached 95 % on every seed, the nearest one outside them (`true`: outside).
pub fn steps_at(points: &[StudyPoint], ratio: f64) -> Option<(f64, bool)> {
    let mut known: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| p.reached == p.seeds && p.seeds > 0)
        .filter_map(|p| Some((p.samples_per_insert, p.steps_to_95?)))
        .collect();
    known.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (first, last) = (*known.first()?, *known.last()?);
    if ratio <= first.0 {
        return Some((first.1, ratio < first.0));
    }
    if ratio >= last.0 {
        return Some((last.1, ratio > last.0));
    }
    let i = known.iter().position(|p| p.0 >= ratio)?;
    let (lo, hi) = (known[i - 1], known[i]);
    let t = (ratio.ln() - lo.0.ln()) / (hi.0.ln() - lo.0.ln());
    Some((lo.1 + t * (hi.1 - lo.1), false))
}

/// The prediction at `actors` processes under `bounds` (`[r, r]`: a fixed ratio `r`).
pub fn predict(
    rates: &Rates,
    points: &[StudyPoint],
    bounds: [f64; 2],
    actors: usize,
) -> Option<Prediction> {
    let offered = actors as f64 * rates.actor_env_steps_per_sec;
    let samples_per_sec = rates.learner_updates_per_sec * rates.batch as f64;
    let flat_out_ratio = samples_per_sec / offered;
    let (ratio, bound) = if flat_out_ratio >= bounds[1] {
        (bounds[1], Bound::ActorsLearnerCapped)
    } else if flat_out_ratio >= bounds[0] {
        (flat_out_ratio, Bound::ActorsLearnerFlatOut)
    } else {
        (bounds[0], Bound::Learner)
    };
    let rate = offered.min(samples_per_sec / ratio);
    let (steps, extrapolated) = steps_at(points, ratio)?;
    Some(Prediction {
        actors,
        samples_per_insert: ratio,
        env_steps_per_sec: rate,
        steps_to_95: steps,
        extrapolated,
        minutes_to_95: steps / rate / 60.0,
        bound,
    })
}

/// The study's points: each configuration's ratio (from its configuration) and its seeds'
/// steps to 95 %.
pub fn study_points(base: &Config, plan: &Plan, results: &[RunResult]) -> Result<Vec<StudyPoint>> {
    let mut out = Vec::new();
    for pc in &plan.configs {
        let Some(&(_, track, seed)) = plan.runs().iter().find(|r| r.0.name == pc.name) else {
            continue;
        };
        let cfg = experiment::run_config(base, plan, pc, track, seed)?;
        anyhow::ensure!(
            cfg.replay.flat_out().is_none() && cfg.replay.samples_per_insert > 0.0,
            "configuration `{}`: the study's rows need a fixed samples_per_insert",
            pc.name
        );
        let runs: Vec<&RunResult> = results.iter().filter(|r| r.config == pc.name).collect();
        let reached: Vec<f64> = runs
            .iter()
            .filter_map(|r| r.steps_to_95.map(|s| s as f64))
            .collect();
        out.push(StudyPoint {
            samples_per_insert: cfg.replay.samples_per_insert,
            steps_to_95: (!reached.is_empty())
                .then(|| reached.iter().sum::<f64>() / reached.len() as f64),
            seeds: runs.len(),
            reached: reached.len(),
        });
    }
    Ok(out)
}

/// The actor counts of the figure: 1, 2, 4, …, 64.
pub const ACTORS: [usize; 7] = [1, 2, 4, 8, 16, 32, 64];

/// What `latentdrive scaling` prints.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub rates: Rates,
    pub study: Vec<StudyPoint>,
    /// The flat-out setting of `rates.bounds`.
    pub flat_out: Vec<Prediction>,
    /// The paper's fixed ratio, 512.
    pub fixed_512: Vec<Prediction>,
    /// Wall-clock to 95 % at 1 actor over that at 8, flat out.
    pub speedup_1_to_8: Option<f64>,
}

/// Computes the report and draws the figure to `out`.
pub fn run(base: &Config, plan_path: &Path, rates_path: &Path, out: &Path) -> Result<Report> {
    let plan = experiment::load_plan(plan_path)?;
    let results = experiment::report(&plan)?;
    let text = std::fs::read_to_string(rates_path)
        .with_context(|| format!("reading {}", rates_path.display()))?;
    let rates: Rates =
        serde_json::from_str(&text).with_context(|| format!("reading {}", rates_path.display()))?;
    anyhow::ensure!(
        rates.actor_env_steps_per_sec > 0.0 && rates.learner_updates_per_sec > 0.0,
        "{}: the rates must be positive",
        rates_path.display()
    );
    anyhow::ensure!(
        0.0 < rates.bounds[0] && rates.bounds[0] <= rates.bounds[1],
        "{}: bounds must be [min, max] with 0 < min <= max",
        rates_path.display()
    );
    let study = study_points(base, &plan, &results)?;
    let series = |bounds: [f64; 2]| -> Result<Vec<Prediction>> {
        ACTORS
            .iter()
            .map(|&k| {
                predict(&rates, &study, bounds, k)
                    .context("no ratio of the study reached 95 % on every seed")
            })
            .collect()
    };
    let flat_out = series(rates.bounds)?;
    let fixed_512 = series([512.0, 512.0])?;
    let speedup_1_to_8 = Some(flat_out[0].minutes_to_95 / flat_out[3].minutes_to_95);
    let report = Report {
        rates,
        study,
        flat_out,
        fixed_512,
        speedup_1_to_8,
    };
    draw(&report, out)?;
    Ok(report)
}

const COLOURS: [RGBColor; 3] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
];

/// The figure: minutes to 95 % against actor processes, both logarithmic; each predicted point
/// coloured by what sets its pace, the real runs as black crosses.
// Long because it is one figure's drawing calls in the order plotters needs them.
fn draw(report: &Report, out: &Path) -> Result<()> {
    let (w, h) = (900u32, 560u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        crate::plots::register_font();
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let all = report.flat_out.iter().chain(&report.fixed_512);
        let (mut y0, mut y1) = (f64::INFINITY, 0.0f64);
        for p in all {
            (y0, y1) = (y0.min(p.minutes_to_95), y1.max(p.minutes_to_95));
        }
        let real: Vec<(f64, f64)> = report
            .rates
            .runs
            .iter()
            .filter_map(|r| {
                let (steps, _) = steps_at(&report.study, r.samples_per_insert)?;
                Some((r.actors as f64, steps / r.env_steps_per_sec / 60.0))
            })
            .collect();
        for &(_, m) in &real {
            (y0, y1) = (y0.min(m), y1.max(m));
        }
        let title = format!(
            "Predicted minutes to 95 % training success ({})",
            report.rates.machine
        );
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(
                (0.8f64..80.0)
                    .log_scale()
                    .with_key_points(ACTORS.iter().map(|&k| k as f64).collect()),
                ((y0 * 0.7).max(1e-3)..(y1 * 1.5))
                    .log_scale()
                    .with_key_points((-6..=8).map(|e| 2f64.powi(e)).collect()),
            )
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("actor processes")
            .y_desc("minutes to 95 %")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| {
                if *y >= 1.0 {
                    format!("{y:.0}")
                } else {
                    format!("{y:.2}")
                }
            })
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(plot_err)?;
        let [lo, hi] = report.rates.bounds;
        for (name, preds, style) in [
            (
                format!("flat out, samples per insert in [{lo}, {hi}]"),
                &report.flat_out,
                0,
            ),
            (
                "fixed 512 samples per insert (the paper's pace)".to_string(),
                &report.fixed_512,
                1,
            ),
        ] {
            let colour = COLOURS[style];
            let line: Vec<(f64, f64)> = preds
                .iter()
                .map(|p| (p.actors as f64, p.minutes_to_95))
                .collect();
            chart
                .draw_series(LineSeries::new(line, colour.stroke_width(2)))
                .map_err(plot_err)?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                });
            for p in preds.iter() {
                let at = (p.actors as f64, p.minutes_to_95);
                let marker = match p.bound {
                    Bound::Learner => Cross::new(at, 6, colour.stroke_width(2)).into_dyn(),
                    _ => Circle::new(at, 4, colour.filled()).into_dyn(),
                };
                chart
                    .draw_series(std::iter::once(marker))
                    .map_err(plot_err)?;
            }
        }
        // Labels of what sets the pace, once per change along the flat-out curve, under it.
        let mut last = None;
        for p in &report.flat_out {
            if last != Some(p.bound) {
                chart
                    .draw_series(std::iter::once(Text::new(
                        format!("from {}: {}", p.actors, p.bound.label()),
                        (p.actors as f64 * 1.04, p.minutes_to_95 * 0.93),
                        ("sans-serif", 12).into_font().color(&COLOURS[0]),
                    )))
                    .map_err(plot_err)?;
                last = Some(p.bound);
            }
        }
        chart
            .draw_series(std::iter::once(Text::new(
                "● actors set the pace   ✕ the learner sets the pace".to_string(),
                (0.85, (y0 * 0.7).max(1e-3) * 1.05),
                ("sans-serif", 12).into_font().color(&BLACK),
            )))
            .map_err(plot_err)?;
        if !real.is_empty() {
            chart
                .draw_series(
                    real.iter()
                        .map(|&at| TriangleMarker::new(at, 7, BLACK.filled())),
                )
                .map_err(plot_err)?
                .label("real runs on this machine (measured rate, the study's steps)")
                .legend(|(x, y)| TriangleMarker::new((x + 9, y), 6, BLACK.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    latentdrive_common::image::write_rgb_png(out, w, h, &buf)
        .with_context(|| format!("writing {}", out.display()))
}

fn plot_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing the scaling figure: {e}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(r: f64, steps: Option<f64>) -> StudyPoint {
        StudyPoint {
            samples_per_insert: r,
            steps_to_95: steps,
            seeds: 3,
            reached: if steps.is_some() { 3 } else { 1 },
        }
    }

    fn rates() -> Rates {
        Rates {
            date: "today".into(),
            machine: "test".into(),
            actor_env_steps_per_sec: 400.0,
            learner_updates_per_sec: 800.0,
            batch: 512,
            bounds: [32.0, 512.0],
            runs: Vec::new(),
        }
    }

    #[test]
    fn steps_interpolate_in_log_ratio_and_hold_the_nearest_outside() {
        let pts = [
            point(512.0, Some(80_000.0)),
            point(128.0, Some(100_000.0)),
            point(8.0, None),
        ];
        assert_eq!(steps_at(&pts, 512.0), Some((80_000.0, false)));
        // 256 is half way from 128 to 512 in log-ratio.
        let (mid, outside) = steps_at(&pts, 256.0).unwrap();
        assert!((mid - 90_000.0).abs() < 1e-6 && !outside);
        // Below 128 (8 never reached 95 % on every seed): 128's, flagged.
        assert_eq!(steps_at(&pts, 32.0), Some((100_000.0, true)));
        assert_eq!(steps_at(&pts, 1000.0), Some((80_000.0, true)));
        assert_eq!(steps_at(&[point(8.0, None)], 8.0), None);
    }

    #[test]
    fn the_pace_is_the_actors_until_the_ratio_reaches_its_lower_bound() {
        let pts = [point(512.0, Some(80_000.0)), point(32.0, Some(160_000.0))];
        let r = rates();
        // One actor offers 400/s; the learner could serve 800·512/400 = 1024 per insert: held
        // at 512, the actors set the pace.
        let one = predict(&r, &pts, r.bounds, 1).unwrap();
        assert_eq!(
            (one.samples_per_insert, one.bound),
            (512.0, Bound::ActorsLearnerCapped)
        );
        assert_eq!(one.env_steps_per_sec, 400.0);
        assert!((one.minutes_to_95 - 80_000.0 / 400.0 / 60.0).abs() < 1e-9);
        // Eight offer 3 200/s: 128 per insert, the learner flat out.
        let eight = predict(&r, &pts, r.bounds, 8).unwrap();
        assert_eq!(
            (eight.samples_per_insert, eight.bound),
            (128.0, Bound::ActorsLearnerFlatOut)
        );
        assert_eq!(eight.env_steps_per_sec, 3200.0);
        // Sixty-four would need 16 per insert, below 32: the learner's 12 800/s sets the pace.
        let many = predict(&r, &pts, r.bounds, 64).unwrap();
        assert_eq!(
            (many.samples_per_insert, many.bound),
            (32.0, Bound::Learner)
        );
        assert_eq!(many.env_steps_per_sec, 800.0 * 512.0 / 32.0);
        // At the paper's fixed 512 the learner's 800/s caps every count above two actors.
        let fixed = predict(&r, &pts, [512.0, 512.0], 8).unwrap();
        assert_eq!(
            (fixed.env_steps_per_sec, fixed.bound),
            (800.0, Bound::Learner)
        );
    }
}
