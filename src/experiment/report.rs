//! The plan's tables (`results.csv`, `results.md`), its grids of greedy success and its
//! training curves, from the runs' results.

use super::plan::{Plan, PlanConfig, TrainOn, check_plan, run_dir, slug};
use super::result::{Curve, RunResult, finished_result, success_curve};
use crate::plots::{Grid, Series, line_chart};
use anyhow::Result;
use latentdrive_actor::eval::EvalReport;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Rewrites the tables and curves from the plan's finished runs (those with a `result.json`
/// for the plan's current budget) without training or evaluating anything: for results
/// gathered from other machines, or after a change to how the tables or curves are drawn.
pub fn report(plan: &Plan) -> Result<Vec<RunResult>> {
    check_plan(plan)?;
    let mut results = Vec::new();
    for (pc, track, seed) in plan.runs() {
        let done = run_dir(plan, pc, track, seed).join("result.json");
        results.extend(finished_result(&done, pc.max_steps(plan))?);
    }
    write_tables(plan, &results)?;
    write_curves(plan)?;
    Ok(results)
}

/// (configuration, training track, evaluation track, evaluation weather).
type GroupKey = (String, String, String, String);

/// Mean and sample standard deviation (n − 1: three seeds are a sample of the seeds one could
/// run; 0 for a single value).
pub(super) fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let m = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (m, 0.0);
    }
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, v.sqrt())
}

/// `x` rounded to `places` decimals, as results.csv shows it.
fn rounded(x: f64, places: i32) -> f64 {
    let k = 10f64.powi(places);
    (x * k).round() / k
}

/// One row of `results.csv`: one run's evaluation on one track and weather.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
pub struct ResultRow {
    pub config: String,
    pub train_track: String,
    pub seed: u64,
    pub eval_track: String,
    pub eval_weather: String,
    pub episodes: usize,
    pub success_rate: f64,
    pub own_lane_fraction: f64,
    pub mean_abs_dsteer: f64,
    pub mean_return: f64,
    pub crash_rate: f64,
    pub train_seconds: f64,
    pub env_steps: u64,
    pub steps_to_90: Option<u64>,
    pub seconds_to_90: Option<f64>,
    #[serde(default)]
    pub steps_to_95: Option<u64>,
    #[serde(default)]
    pub seconds_to_95: Option<f64>,
}

impl ResultRow {
    /// Run `r`'s evaluation `e`, rounded as the table shows it (fractions to 4 decimals,
    /// returns to 2, seconds to whole ones).
    fn of(r: &RunResult, e: &EvalReport) -> ResultRow {
        ResultRow {
            config: r.config.clone(),
            train_track: r.track.clone(),
            seed: r.seed,
            eval_track: e.track.clone(),
            eval_weather: e.weather.clone(),
            episodes: e.episodes,
            success_rate: rounded(e.success_rate, 4),
            own_lane_fraction: rounded(e.own_lane_fraction, 4),
            mean_abs_dsteer: rounded(e.mean_abs_dsteer, 4),
            mean_return: rounded(e.mean_return, 2),
            crash_rate: rounded(e.crash_rate, 4),
            train_seconds: rounded(r.seconds, 0),
            env_steps: r.env_steps,
            steps_to_90: r.steps_to_90,
            seconds_to_90: r.seconds_to_90.map(|s| rounded(s, 0)),
            steps_to_95: r.steps_to_95,
            seconds_to_95: r.seconds_to_95.map(|s| rounded(s, 0)),
        }
    }
}

/// `results.csv` (one row per run and evaluation, [`ResultRow`]) and `results.md` (means ±
/// sample standard deviation over seeds).
pub fn write_tables(plan: &Plan, results: &[RunResult]) -> Result<()> {
    let dir = Path::new(&plan.dir);
    std::fs::create_dir_all(dir)?;
    let rows: Vec<ResultRow> = results
        .iter()
        .flat_map(|r| r.evals.iter().map(move |e| ResultRow::of(r, e)))
        .collect();
    let csv = latentdrive_common::messages::write_csv(&rows)?;
    std::fs::write(dir.join("results.csv"), csv)?;
    let mut groups: BTreeMap<GroupKey, Vec<(&RunResult, &EvalReport)>> = BTreeMap::new();
    for r in results {
        for e in &r.evals {
            groups
                .entry((
                    r.config.clone(),
                    r.track.clone(),
                    e.track.clone(),
                    e.weather.clone(),
                ))
                .or_default()
                .push((r, e));
        }
    }
    let mut md = String::from(
        "| config | trained on | evaluated on | weather | seeds | success | own lane | mean \\|Δsteer\\| | return | train time | steps to 90 % | time to 90 % | steps (time) to 95 % |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for ((c, t, et, ew), rows) in &groups {
        let col = |f: &dyn Fn(&EvalReport) -> f64| {
            mean_std(&rows.iter().map(|(_, e)| f(e)).collect::<Vec<_>>())
        };
        let (s, ss) = col(&|e| e.success_rate * 100.0);
        let (l, ls) = col(&|e| e.own_lane_fraction * 100.0);
        let (j, js) = col(&|e| e.mean_abs_dsteer);
        let (ret, rets) = col(&|e| e.mean_return);
        let (secs, _) = mean_std(
            &rows
                .iter()
                .map(|(r, _)| r.seconds / 60.0)
                .collect::<Vec<_>>(),
        );
        let (steps, time) = reached(rows, |r| r.steps_to_90.zip(r.seconds_to_90));
        let to_95 = match reached(rows, |r| r.steps_to_95.zip(r.seconds_to_95)) {
            (some, same) if some == same => some,
            (steps, time) => format!("{steps} ({time})"),
        };
        md.push_str(&format!(
            "| {c} | {t} | {et} | {ew} | {} | {s:.1} ± {ss:.1} % | {l:.1} ± {ls:.1} % | {j:.3} ± {js:.3} | {ret:.1} ± {rets:.1} | {secs:.1} min | {steps} | {time} | {to_95} |\n",
            rows.len()
        ));
    }
    std::fs::write(dir.join("results.md"), md)?;
    write_grids(plan, results)
}

/// The mean steps and minutes at which the runs' training success first reached a level
/// (`at`: steps and seconds), or "k of n runs" when not all of them reached it.
fn reached(
    rows: &[(&RunResult, &EvalReport)],
    at: impl Fn(&RunResult) -> Option<(u64, f64)>,
) -> (String, String) {
    let hits: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|(r, _)| at(r).map(|(steps, secs)| (steps as f64, secs / 60.0)))
        .collect();
    if hits.len() == rows.len() {
        let steps: Vec<f64> = hits.iter().map(|h| h.0).collect();
        let minutes: Vec<f64> = hits.iter().map(|h| h.1).collect();
        (
            format!("{:.0}", mean_std(&steps).0),
            format!("{:.1} min", mean_std(&minutes).0),
        )
    } else {
        let some = format!("{} of {} runs", hits.len(), rows.len());
        (some.clone(), some)
    }
}

/// `grid-<config>-<track>.png` for each configuration and training track evaluated in more
/// than one cell: greedy success, mean over seeds, per evaluation track (rows) and weather
/// (columns).
fn write_grids(plan: &Plan, results: &[RunResult]) -> Result<()> {
    for pc in &plan.configs {
        for &track in &plan.tracks {
            let runs: Vec<&RunResult> = results
                .iter()
                .filter(|r| r.config == pc.name && r.track == track.name())
                .collect();
            let mut rows: Vec<String> = Vec::new();
            let mut columns: Vec<String> = Vec::new();
            for e in runs.iter().flat_map(|r| &r.evals) {
                if !rows.contains(&e.track) {
                    rows.push(e.track.clone());
                }
                if !columns.contains(&e.weather) {
                    columns.push(e.weather.clone());
                }
            }
            if rows.len() * columns.len() < 2 {
                continue;
            }
            let cell = |row: &str, column: &str| {
                let xs: Vec<f64> = runs
                    .iter()
                    .flat_map(|r| &r.evals)
                    .filter(|e| e.track == row && e.weather == column)
                    .map(|e| e.success_rate * 100.0)
                    .collect();
                (!xs.is_empty()).then(|| mean_std(&xs).0)
            };
            let values = rows
                .iter()
                .map(|row| columns.iter().map(|c| cell(row, c)).collect())
                .collect();
            let title = format!(
                "{} trained on {track}: greedy success, {} seed{}",
                pc.name,
                runs.len(),
                if runs.len() == 1 { "" } else { "s" }
            );
            let grid = Grid {
                title: &title,
                rows,
                columns,
                values,
            };
            let file = format!("grid-{}-{track}.png", slug(&pc.name));
            grid.write(&Path::new(&plan.dir).join(file))?;
        }
    }
    Ok(())
}

/// The training-success curves of a configuration's finished runs on `track` (the runs the
/// table counts: `finished_result`), one per seed: a run still training (or stopped part way)
/// would pull the mean down where its curve ends.
pub(super) fn finished_curves(plan: &Plan, pc: &PlanConfig, track: TrainOn) -> Result<Vec<Curve>> {
    let mut curves = Vec::new();
    for &seed in pc.seeds(plan) {
        let dir = run_dir(plan, pc, track, seed);
        if finished_result(&dir.join("result.json"), pc.max_steps(plan))?.is_some() {
            curves.push(success_curve(&dir, 0.9).0);
        }
    }
    curves.retain(|c| !c.is_empty());
    Ok(curves)
}

/// `curves-<track>.png`: training success against environment steps, each configuration's
/// mean over seeds with its minimum and maximum.
pub fn write_curves(plan: &Plan) -> Result<()> {
    for &track in &plan.tracks {
        // (name, mean, band) per configuration.
        type Curve = (String, Vec<(f64, f64)>, Vec<(f64, f64, f64)>);
        let mut series: Vec<Curve> = Vec::new();
        for pc in &plan.configs {
            let curves = finished_curves(plan, pc, track)?;
            if curves.is_empty() {
                continue;
            }
            // Resample on a common grid of environment steps.
            let grid: Vec<f64> = (0..=100)
                .map(|k| pc.max_steps(plan) as f64 * k as f64 / 100.0)
                .collect();
            let at = |c: &Vec<(f64, f64)>, x: f64| {
                c.iter()
                    .take_while(|p| p.0 <= x)
                    .last()
                    .map_or(0.0, |p| p.1)
            };
            let (mut mean, mut band) = (Vec::new(), Vec::new());
            for &x in &grid {
                let ys: Vec<f64> = curves.iter().map(|c| at(c, x)).collect();
                mean.push((x, ys.iter().sum::<f64>() / ys.len() as f64));
                band.push((
                    x,
                    ys.iter().cloned().fold(f64::INFINITY, f64::min),
                    ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
                ));
            }
            let name = if curves.len() > 1 {
                format!(
                    "{} (mean of {} seeds; shaded: min–max)",
                    pc.name,
                    curves.len()
                )
            } else {
                band.clear();
                pc.name.clone()
            };
            series.push((name, mean, band));
        }
        let s: Vec<Series<'_>> = series
            .iter()
            .map(|(n, p, b)| Series {
                name: n,
                points: p.clone(),
                band: b.clone(),
            })
            .collect();
        line_chart(
            &Path::new(&plan.dir).join(format!("curves-{}.png", track.name())),
            &format!("Training success on {track} (mean of 100 episodes)"),
            "environment steps",
            "success",
            &s,
        )?;
    }
    Ok(())
}
