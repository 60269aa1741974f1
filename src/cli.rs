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
    /// Verbose: LatentDrive's debug logs and the libraries' (zenoh, wgpu) info logs; without
    /// it only LatentDrive's own info and everyone's warnings show (RUST_LOG overrides both).
    #[arg(long, short, global = true)]
    pub verbose: bool,
    /// Print the whole configuration in force at start-up (it is also saved in the run folder).
    #[arg(long, global = true)]
    pub print_config: bool,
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
    /// The main job: replay service, learner and actors on this machine over an embedded zenoh
    /// router, with a live progress line and a run folder.
    Train(TrainCmdArgs),
    /// The replay-buffer service alone (for other machines).
    Replay(RoleArgs),
    /// The learner alone (for other machines).
    Learner(LearnerArgs),
    /// An actor alone: N environments, the encoder, ε-greedy actions (run as many as you like).
    Actor(ActorArgs),
    /// Evaluate a policy greedily and print success rate, own-lane fraction, steering jerk and
    /// return.
    Eval(PolicyEvalArgs),
    /// Benchmarks of the distributed loop's parts.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Run a plan of configurations × tracks × seeds (train, then evaluate), and write a results
    /// table and learning curves. Run the same command again to continue a stopped plan.
    Experiment(ExperimentArgs),
    /// A live table of a run: actors alive, steps/s, replay size and ingest, gaps and rejected
    /// messages, learner updates/s, loss, mean Q, policy lag, recent success rate.
    Monitor(MonitorArgs),
    /// A zenoh router (the same zenoh as every role): one per machine, connected to the other
    /// machines' routers with --connect, every role on the machine a client of it. zenohd
    /// (docker/) does the same job with the REST plugin beside it. A full zenoh configuration
    /// (access control, authentication) can be given as a JSON5 file in $ZENOH_CONFIG.
    Router(RouterArgs),
    /// Ask a role for its status: prints its JSON and exits 0 if it answers within the timeout,
    /// 1 if not (a health check for containers and scripts).
    Status(StatusArgs),
    /// Predict the wall-clock to 95 % training success for 1 to 64 actor processes from a
    /// replay-ratio study and measured rates, print it and draw it (docs/scaling.md).
    Scaling(ScalingArgs),
}

#[derive(Debug, Args)]
pub struct ScalingArgs {
    /// The replay-ratio study (its finished runs give the steps to 95 % at each ratio).
    #[arg(long, default_value = "config/plans/replay-ratio.toml")]
    pub plan: PathBuf,
    /// The measured rates (JSON: actor env steps/s, learner updates/s, batch, the flat-out
    /// bounds, real runs; see docs/scaling.md).
    #[arg(long, default_value = "docs/scaling-rates.json")]
    pub rates: PathBuf,
    /// Where the figure goes (PNG).
    #[arg(long, default_value = "docs/img/scaling.png")]
    pub out: PathBuf,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct StatusArgs {
    #[command(flatten)]
    pub net: NetArgs,
    /// The role: actor, replay, learner or trainer.
    #[arg(long)]
    pub role: String,
    /// The role's id (`auto`: this host's actor id, as `actor --id auto` picks it).
    #[arg(long, default_value = "0", env = "LATENTDRIVE_ACTOR_ID")]
    pub id: String,
    /// Seconds to wait for an answer.
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
}

#[derive(Debug, Args)]
pub struct RouterArgs {
    /// Endpoint(s) to listen on.
    #[arg(long, default_value = "tcp/0.0.0.0:7447")]
    pub listen: Vec<String>,
    /// Other routers to connect to, e.g. tcp/10.0.0.5:7447 (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
}

/// Without --connect (and no endpoint in the configuration) the monitor and `status` connect to
/// the local `latentdrive train` on tcp/127.0.0.1:7447.
#[derive(Debug, Args)]
pub struct MonitorArgs {
    #[command(flatten)]
    pub net: NetArgs,
    /// Print the table once after this many seconds and exit (for scripts).
    #[arg(long)]
    pub once_after: Option<f64>,
    /// With --once-after: print what it saw as one JSON object (actors alive, every role's
    /// status) instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// The plan (TOML; see config/plans/).
    #[arg(long)]
    pub plan: PathBuf,
    /// Train nothing: rewrite results.md, results.csv and the curves from the runs already
    /// finished (e.g. run folders gathered from other machines).
    #[arg(long)]
    pub report_only: bool,
    /// Runs trained at once. Each run keeps about two cores busy (the actor's rendering and
    /// the learner), so 1 on a 2-core machine and about half the cores on a larger one; more
    /// runs at once make each slower, so their minutes no longer compare with a run alone.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub jobs: u64,
    /// Train and evaluate only these runs: a configuration's name (`best`), or one of its
    /// seeds (`best/2`); repeatable. Finished runs of the others still make the tables.
    #[arg(long, value_name = "NAME[/SEED]")]
    pub only: Vec<crate::experiment::RunFilter>,
}

/// Where a role joins the network and which run it belongs to.
#[derive(Debug, Args, Clone, Default)]
pub struct NetArgs {
    /// Zenoh endpoint(s) to connect to, e.g. tcp/10.0.0.5:7447 (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh endpoint(s) to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh mode: peer, client or router [default: the config's `net.mode`; client when
    /// --connect is given].
    #[arg(long)]
    pub mode: Option<String>,
    /// Run name (the `<run>` of every key) [default: the config's `run.name`].
    #[arg(long)]
    pub run: Option<String>,
    /// Run folder [default: the config's `run.dir`].
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// User name for a zenoh router with user/password authentication [default: the config's
    /// `net.user`].
    #[arg(long, env = "LATENTDRIVE_ZENOH_USER")]
    pub user: Option<String>,
    /// Password for `--user`. Give it by environment rather than on the command line; it is
    /// never printed or saved.
    #[arg(long, env = "LATENTDRIVE_ZENOH_PASSWORD", hide_env_values = true)]
    pub password: Option<String>,
}

#[derive(Debug, Args)]
pub struct RoleArgs {
    #[command(flatten)]
    pub net: NetArgs,
    /// This role's id (its status and liveliness keys end with it).
    #[arg(long, default_value = "0")]
    pub id: String,
}

#[derive(Debug, Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub net: NetArgs,
    #[arg(long, default_value = "0")]
    pub id: String,
    /// Continue from the newest checkpoint in the run folder.
    #[arg(long)]
    pub resume: bool,
    /// Stop after this many updates (0: run until stopped).
    #[arg(long, default_value_t = 0)]
    pub max_updates: u64,
}

#[derive(Debug, Args)]
pub struct ActorArgs {
    #[command(flatten)]
    pub net: NetArgs,
    /// This actor's id: transitions go to `transitions/<id>`; it also seeds its episodes.
    /// `auto` derives a stable id from the host name (for replicas that share one command line,
    /// as `docker compose --scale actor=8` does; give explicit 0..N-1 for Ape-X's per-actor ε).
    #[arg(long, default_value = "0", env = "LATENTDRIVE_ACTOR_ID")]
    pub id: String,
    /// How many actors the run has (for Ape-X's per-actor ε).
    #[arg(long, default_value_t = 1)]
    pub actors: usize,
    /// Environments in this process [default: the config's `actor.envs`].
    #[arg(long)]
    pub envs: Option<usize>,
    /// Stop after this many of this actor's environment steps (0: run until stopped).
    #[arg(long, default_value_t = 0)]
    pub max_steps: u64,
}

#[derive(Debug, Args)]
pub struct TrainCmdArgs {
    #[command(flatten)]
    pub net: NetArgs,
    /// Actor processes [default: the config's `run.actors`].
    #[arg(long)]
    pub actors: Option<usize>,
    /// Stop after this many environment steps, all actors together [default: the config's
    /// `run.max_steps`].
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Run every role as a thread of this process instead of a child process.
    #[arg(long)]
    pub in_process: bool,
    /// Resume: the learner from its newest checkpoint, the replay service from its snapshot.
    #[arg(long)]
    pub resume: bool,
    /// After training, evaluate the final policy on this many episodes (0: skip).
    #[arg(long, default_value_t = 0)]
    pub eval_episodes: usize,
}

#[derive(Debug, Args)]
pub struct PolicyEvalArgs {
    /// A learner checkpoint folder, a run folder (its newest checkpoint) or a shipped policy
    /// folder (models/policy-*) [default: models/policy-general, the shipped general driver].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[command(flatten)]
    pub world: WorldArgs,
    /// Episodes [default: the config's `eval.episodes`].
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Record the episodes (RGB, labels, steering, reward, pose) to this MCAP file.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Also write a picture strip of the first evaluation episode to this PNG: for evenly spaced
    /// frames, the camera image above its labels above a steering gauge (bar right of the
    /// centre tick: steering right; full half-width: the largest action).
    #[arg(long)]
    pub strip: Option<PathBuf>,
    /// Frames in the picture strip.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=32))]
    pub strip_frames: u32,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Ingest (transitions/s from K publishers) and batches of 512 served per second.
    Replay(ReplayBenchArgs),
    /// DQN updates per second at batch 512, on 1 and 2 threads.
    Learner(JsonArgs),
    /// Weight broadcast latency, publish → applied, to N subscribers.
    Weights(WeightsBenchArgs),
    /// The whole loop as `train` runs it (the configuration's setting: the paper's by
    /// default), measured after a warm-up: environment steps/s, updates/s, the samples per
    /// insert held, and each role's time by part.
    Loop(LoopBenchArgs),
    /// N light actor sessions (synthetic transitions at a set rate, no rendering) against one
    /// replay service and one learner over a router: what they accept, drop and cost, and
    /// which role saturates first.
    Scale(ScaleBenchArgs),
    /// A long run of N light actor sessions (or, with `--processes`, N actor processes)
    /// against one replay service and one learner: each process's memory sampled every second
    /// and its growth fitted after the warm-up, ingest and sample rates in 10 s windows, the
    /// largest queues, and what was sent against what was accepted. `--check` fails on growth
    /// past 5 % (or 8 MB), a window under half the median rate, or a transition lost.
    Soak(SoakBenchArgs),
}

#[derive(Debug, Args)]
pub struct SoakBenchArgs {
    /// Actor sessions (each its own zenoh session and sequence numbers), or with
    /// `--processes` actor processes (1 to 64).
    #[arg(long, default_value_t = 64)]
    pub actors: usize,
    /// Transitions each synthetic actor offers per second (not with `--processes`: real actors
    /// step as fast as they can and the rate limiter allows).
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Real actor processes (`latentdrive actor`: simulating, rendering and encoding) instead
    /// of synthetic sessions; each one's memory is fitted too, and at the end they are stopped
    /// and every transition they made is checked to have been accepted exactly once.
    #[arg(long)]
    pub processes: bool,
    /// Environments in each actor process (with `--processes`).
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// The rate limiter's samples per insert [default: the configuration's, 512, which holds
    /// ingest to the learner's pace; a small value lets the actors' offer through].
    #[arg(long)]
    pub samples_per_insert: Option<f64>,
    /// Seconds before the measurement (the table fills, learning starts).
    #[arg(long, default_value_t = 60.0)]
    pub warmup: f64,
    /// Seconds measured.
    #[arg(long, default_value_t = 600.0)]
    pub seconds: f64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Exit with an error when the verdict fails.
    #[arg(long)]
    pub check: bool,
    /// Also write every second's sample to this CSV file.
    #[arg(long)]
    pub csv: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct ScaleBenchArgs {
    /// Actor sessions (each its own zenoh session and sequence numbers).
    #[arg(long, default_value_t = 16)]
    pub actors: usize,
    /// Transitions each actor offers per second (a rendering actor of 8 envs gives ~500).
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// The rate limiter's samples per insert [default: the configuration's, 512].
    #[arg(long)]
    pub samples_per_insert: Option<f64>,
    /// Seconds before the measurement.
    #[arg(long, default_value_t = 8.0)]
    pub warmup: f64,
    /// Seconds measured.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// After the measurement, stop the learner (SIGSTOP) for this many seconds while the actors
    /// go on offering, and report what the replay service let in meanwhile and how old its
    /// status got (0: skip). With
    /// `replay.samples_per_insert_bounds` at most two `rate_tolerance`s (and the batches in
    /// flight) should get in.
    #[arg(long, default_value_t = 0.0)]
    pub stop_learner: f64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct LoopBenchArgs {
    /// Actor processes.
    #[arg(long, default_value_t = 1)]
    pub actors: usize,
    /// Environment steps before the measurement starts (learning starts, weights flow).
    #[arg(long, default_value_t = 4000)]
    pub warmup: u64,
    /// Environment steps measured.
    #[arg(long, default_value_t = 20000)]
    pub steps: u64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct JsonArgs {
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct ReplayBenchArgs {
    /// Publisher processes.
    #[arg(long, default_value_t = 4)]
    pub publishers: usize,
    /// Seconds per phase.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// The table's capacity (filled by the ingest phase when it is small enough, and filled
    /// whole for the co-located phase).
    #[arg(long, default_value_t = 7500)]
    pub capacity: usize,
    /// Snapshot the table every this many seconds (as replay.snapshot_every_s does), to see
    /// what snapshots cost sampling [default: none during the bench].
    #[arg(long)]
    pub snapshot_every: Option<f64>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct WeightsBenchArgs {
    /// Subscribing actors.
    #[arg(long, default_value_t = 16)]
    pub actors: usize,
    /// Broadcasts timed.
    #[arg(long, default_value_t = 200)]
    pub broadcasts: usize,
    #[arg(long)]
    pub json: bool,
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
    /// Start from the weights of this trained model folder (fine-tuning: a fresh optimizer,
    /// step 0) instead of a random initialization; ignored when --resume finds a checkpoint.
    #[arg(long, value_name = "MODEL")]
    pub init: Option<PathBuf>,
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
    /// A label-autoencoder model folder (trained with `perception.input = "labels"`, e.g. by
    /// config/encoder-ceiling.toml): its IoU on the same frames, the ceiling of any RGB
    /// encoder with this bottleneck, is reported beside the model's.
    #[arg(long)]
    pub ceiling: Option<PathBuf>,
    /// Write one picture per weather (grid-<weather>.png: RGB | truth | prediction) here.
    #[arg(long)]
    pub grids: Option<PathBuf>,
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
    /// Track layout: straight, right-turn, left-turn, curvy, s-bend, hairpin, random, town
    /// [default: the config's]. Given, it replaces the config's `sim.tracks` mix too.
    #[arg(long)]
    pub track: Option<TrackKind>,
    /// Weather: clear, overcast, wet, sunset, fog, night, heavy-rain [default: the config's].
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
    /// Weather: clear, overcast, wet, sunset, fog, night, heavy-rain [default: the config's].
    #[arg(long)]
    pub weather: Option<Weather>,
    /// Seed the tracks are built from.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
}
