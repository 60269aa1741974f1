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
    /// Record the perception data set: random driving over every track kind and weather,
    /// RGB and label images into one MCAP file (Foxglove opens it).
    Collect(CollectArgs),
    /// The perception model: train, evaluate, measure.
    #[command(subcommand)]
    Perception(PerceptionCommand),
}

#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Episodes to record [default: the config's `collect.episodes`].
    #[arg(long)]
    pub episodes: Option<u32>,
    /// Seed of the episodes and random decisions [default: the config's `collect.seed`].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Output file.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Subcommand)]
pub enum PerceptionCommand {
    /// Train the encoder–decoder on a data set (weighted per-pixel cross-entropy, Adam), with
    /// metrics.csv, checkpoints, and grid.png (RGB | truth | prediction on held-out frames).
    Train(TrainArgs),
    /// Per-class IoU, mean IoU and pixel accuracy, for weather seen in training and held out.
    Eval(EvalArgs),
    /// Encoder speed (batch 1 and 16) and training-step time for each width preset.
    Bench(PerceptionBenchArgs),
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Data set recorded by `latentdrive collect`.
    #[arg(long)]
    pub data: PathBuf,
    /// Model folder to write (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Width preset: full, slim, tiny [default: the config's `perception.preset`].
    #[arg(long)]
    pub preset: Option<String>,
    /// Training steps [default: the config's `perception.train_steps`].
    #[arg(long)]
    pub steps: Option<u64>,
    /// Continue from the folder's last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Print the final report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Model folder written by `perception train`.
    #[arg(long)]
    pub model: PathBuf,
    /// Data set to evaluate on (recorded with another seed than the training one).
    #[arg(long)]
    pub data: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct PerceptionBenchArgs {
    /// Presets to measure, comma-separated.
    #[arg(long, default_value = "tiny,slim,full", value_delimiter = ',')]
    pub presets: Vec<String>,
    /// Repetition multiplier (more is steadier, slower).
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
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
