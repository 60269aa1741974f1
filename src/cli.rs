//! Command-line arguments.

use clap::{Args, Parser, Subcommand};
use latentdrive_common::config::{TrackKind, Weather};
use std::path::PathBuf;

/// LatentDrive: learning to steer from pixels through a semantic latent, with distributed DQN
/// over Eclipse Zenoh.
#[derive(Debug, Parser)]
#[command(name = "latentdrive", version, about, long_about = None)]
pub struct Cli {
    /// Configuration file (TOML; see config/default.toml for every key). Without it the
    /// built-in defaults apply, which are the values in config/default.toml.
    #[arg(long, global = true, env = "LATENTDRIVE_CONFIG")]
    pub config: Option<PathBuf>,
    /// Log at debug level (RUST_LOG overrides).
    #[arg(long, short, global = true)]
    pub verbose: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// The driving simulator: look at it, measure it.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Drive every track with a pure-pursuit reference driver and write picture strips of the
    /// drives: a look at the whole world in one command.
    Demo(DemoArgs),
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Drive straight ahead and write each frame's RGB image and colour-coded label image
    /// (DIR/rgb_000.png …, DIR/labels_000.png …).
    Render(RenderArgs),
    /// Measure environment steps per second, rendered and physics-only.
    Bench(BenchArgs),
}

/// Track and weather overrides shared by the simulator commands.
#[derive(Debug, Args)]
pub struct WorldArgs {
    /// Track layout: straight, right-turn, left-turn, curvy [default: the config's].
    #[arg(long)]
    pub track: Option<TrackKind>,
    /// Weather: clear, overcast, wet, sunset, fog [default: the config's].
    #[arg(long)]
    pub weather: Option<Weather>,
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    /// Seed the track is built from.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number of frames (the first is the start of the episode).
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    /// Environments stepped and rendered together.
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
    /// Vector steps to time (each steps every environment).
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Print one JSON object instead of a sentence.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Weather: clear, overcast, wet, sunset, fog [default: the config's].
    #[arg(long)]
    pub weather: Option<Weather>,
    /// Seed the tracks are built from.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
}
