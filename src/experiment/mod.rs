//! `latentdrive experiment --plan FILE`: named configurations × training tracks × seeds, each a
//! `train` followed by greedy evaluations on the named tracks and weathers; one results table
//! (CSV and Markdown) and learning curves with the seeds' spread. A killed experiment resumes
//! where it stopped: finished runs are skipped, an unfinished one resumes from its checkpoint,
//! and a trained run evaluates only the cells it lacks (one the plan gained since, or one a
//! stop cut off: each evaluation is saved as it finishes).
//!
//! - `plan`: the plan file ([`Plan`], [`load_plan`]), its runs and each run's configuration
//!   ([`run_config`]) and folder, `--only` ([`RunFilter`]).
//! - `run`: running the plan ([`run()`]): runs in parallel, each trained then evaluated.
//! - `result`: what a run leaves ([`RunResult`]: its `result.json`), its success curve.
//! - `report`: the tables (`results.csv` of [`ResultRow`]s, `results.md`), the grids and the
//!   curves, and [`report()`], which writes them from the finished runs alone.

mod plan;
mod report;
mod result;
mod run;

pub use plan::{Plan, PlanConfig, RunFilter, TrainOn, load_plan, mix_families, run_config};
pub use report::{ResultRow, report, write_curves, write_tables};
pub use result::{Curve, RunResult, success_curve};
pub use run::run;

#[cfg(test)]
mod tests;
