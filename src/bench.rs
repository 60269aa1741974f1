//! `latentdrive bench replay|learner|weights`.

use crate::cli::{ReplayBenchArgs, WeightsBenchArgs};
use anyhow::Result;
use latentdrive_common::config::Config;

pub fn learner(_json: bool) -> Result<()> {
    anyhow::bail!("not built yet")
}

pub fn replay(_config: Config, _args: ReplayBenchArgs) -> Result<()> {
    anyhow::bail!("not built yet")
}

pub fn weights(_config: Config, _args: WeightsBenchArgs) -> Result<()> {
    anyhow::bail!("not built yet")
}
