//! The subcommands, each a thin layer over a crate's library.

use crate::cli::{
    ActorArgs, BenchArgs, BenchCommand, Cli, CollectArgs, Command, DemoArgs, EvalArgs,
    ExperimentArgs, LearnerArgs, MonitorArgs, NetArgs, PerceptionBenchArgs, PerceptionCommand,
    PolicyEvalArgs, RenderArgs, RoleArgs, RouterArgs, SimCommand, StatusArgs, TrainArgs,
    TrainCmdArgs, WorldArgs,
};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use latentdrive_common::classes::colorize;
use latentdrive_common::config::NetMode;
use latentdrive_common::config::{Config, TrackKind};
use latentdrive_common::image::{hstack, vstack, write_rgb_png};
use latentdrive_perception::Preset;
use latentdrive_sim::tools::{self, pursuit_action};
use latentdrive_sim::{Gpu, IMAGE_SIZE, Scenario, VecEnv};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    let config = load_config(&cli)?;
    match cli.command {
        Command::Sim(SimCommand::Render(args)) => sim_render(config, args),
        Command::Sim(SimCommand::Bench(args)) => sim_bench(config, args),
        Command::Demo(args) => demo(config, args),
        Command::Collect(args) => collect(config, args),
        Command::Perception(PerceptionCommand::Train(args)) => perception_train(config, args),
        Command::Perception(PerceptionCommand::Eval(args)) => perception_eval(config, args),
        Command::Perception(PerceptionCommand::Bench(args)) => perception_bench(config, args),
        Command::Train(args) => train(config, args),
        Command::Replay(args) => replay(config, args),
        Command::Learner(args) => learner(config, args),
        Command::Actor(args) => actor(config, args),
        Command::Eval(args) => eval(config, args),
        Command::Bench(BenchCommand::Learner(args)) => crate::bench::learner(args.json),
        Command::Bench(BenchCommand::Replay(args)) => crate::bench::replay(config, args),
        Command::Bench(BenchCommand::Weights(args)) => crate::bench::weights(config, args),
        Command::Experiment(args) => experiment(config, args),
        Command::Monitor(args) => monitor(config, args),
        Command::Router(args) => router(config, args),
        Command::Status(args) => status(config, args),
    }
}

fn load_config(cli: &Cli) -> Result<Config> {
    let config = match &cli.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    Ok(config)
}

fn apply_world(config: &mut Config, world: &WorldArgs) {
    if let Some(t) = world.track {
        config.sim.track = t;
    }
    if let Some(w) = world.weather {
        config.sim.weather = w;
    }
}

/// A progress bar on standard error (hidden when it is not a terminal).
pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} ({per_sec}, {eta} left)")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

fn sim_render(mut config: Config, args: RenderArgs) -> Result<()> {
    apply_world(&mut config, &args.world);
    let gpu = Gpu::new()?;
    let scenario = Scenario::from_config(&config.sim, args.seed);
    let bar = progress_bar(args.frames as u64, "render");
    let written = tools::render_drive(&config.sim, scenario, args.frames, &args.out, gpu, |k| {
        bar.set_position(k as u64)
    })
    .with_context(|| format!("rendering into {}", args.out.display()))?;
    bar.finish_and_clear();
    crate::outln!(
        "wrote {} frames of {} / {} / seed {} to {}",
        written.len() / 2,
        scenario.track,
        scenario.weather,
        scenario.seed,
        args.out.display()
    )?;
    Ok(())
}

fn sim_bench(mut config: Config, args: BenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.envs >= 1 && args.steps >= 1,
        "--envs and --steps must be at least 1"
    );
    apply_world(&mut config, &args.world);
    let gpu = Gpu::new()?;
    let bar = progress_bar(args.steps as u64, "bench");
    let report = tools::bench(&config.sim, args.envs, args.steps, gpu, |k| {
        bar.set_position(k as u64)
    })?;
    bar.finish_and_clear();
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!(
            "{} envs on {}: {:.0} rendered steps/s, {:.0} physics-only steps/s, {:.0} triangles per view ({})",
            report.envs,
            report.track,
            report.steps_per_sec,
            report.physics_steps_per_sec,
            report.triangles_per_view,
            report.adapter
        )?;
    }
    Ok(())
}

fn demo(mut config: Config, args: DemoArgs) -> Result<()> {
    if let Some(w) = args.weather {
        config.sim.weather = w;
    }
    crate::progress!("configuration:\n{}", config.to_toml());
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let gpu = Gpu::new()?;
    let cfg = &config.sim;
    let steps = cfg.max_episode_steps as usize;
    let snapshots = 8;
    let every = steps.div_ceil(snapshots);
    let bar = progress_bar((steps * TrackKind::ALL.len()) as u64, "drive");
    let mut rows = Vec::new();
    for (k, &track) in TrackKind::ALL.iter().enumerate() {
        let scenario = Scenario {
            track,
            weather: cfg.weather,
            seed: args.seed,
        };
        let mut env = VecEnv::new(cfg.clone(), &[scenario], Some(gpu.clone()))?;
        let mut strip: Vec<Vec<u8>> = Vec::new();
        let mut ret = 0.0f32;
        for t in 0..steps {
            if t % every == 0 {
                let (frame, _) = vstack(
                    &[
                        (env.rgb(0), IMAGE_SIZE),
                        (&colorize(env.labels(0)), IMAGE_SIZE),
                    ],
                    IMAGE_SIZE,
                    2,
                );
                strip.push(frame);
            }
            let action = pursuit_action(env.episode(0), cfg, 5.0);
            let info = env.step(&[action])?[0];
            ret += info.reward;
            bar.set_position((k * steps + t + 1) as u64);
            if info.done() {
                break;
            }
        }
        let info = env.infos()[0];
        rows.push(format!(
            "{:<11} {:>6} {:>8.1} {:>8} {:>8.1}m",
            track.name(),
            info.step,
            ret,
            info.crashed,
            info.distance
        ));
        let frames: Vec<(&[u8], u32)> = strip.iter().map(|f| (f.as_slice(), IMAGE_SIZE)).collect();
        let (img, width) = hstack(&frames, IMAGE_SIZE * 2 + 2, 2);
        let path = args.out.join(format!("{}.png", track.name()));
        write_rgb_png(&path, width, IMAGE_SIZE * 2 + 2, &img)?;
    }
    bar.finish_and_clear();
    crate::outln!(
        "{:<11} {:>6} {:>8} {:>8} {:>9}",
        "track",
        "steps",
        "return",
        "crashed",
        "distance"
    )?;
    for row in rows {
        crate::outln!("{row}")?;
    }
    crate::outln!(
        "picture strips (RGB above labels) in {}",
        args.out.display()
    )?;
    Ok(())
}

fn collect(mut config: Config, args: CollectArgs) -> Result<()> {
    if let Some(e) = args.episodes {
        config.collect.episodes = e;
    }
    if let Some(s) = args.seed {
        config.collect.seed = s;
    }
    config.validate()?;
    let gpu = Gpu::new()?;
    let bar = progress_bar(config.collect.episodes as u64, "episodes");
    let summary = latentdrive_perception::collect::collect(
        &config.sim,
        &config.collect,
        &config.perception.held_out_weather,
        &args.out,
        gpu,
        |done| bar.set_position(done),
    )
    .with_context(|| format!("collecting into {}", args.out.display()))?;
    bar.finish_and_clear();
    let s = &summary.stats;
    crate::outln!(
        "recorded {} frames ({} of training weather) from {} episodes, {} steps, into {}",
        s.frames,
        s.train_frames,
        summary.episodes,
        summary.steps,
        args.out.display()
    )?;
    crate::outln!("class frequency / loss weight over the training split:")?;
    for (k, class) in latentdrive_common::Class::ALL.iter().enumerate() {
        crate::outln!(
            "  {:>2} {:<13} {:>8.5} {:>8.5}",
            class.id(),
            class.name(),
            s.class_frequency[k],
            s.class_weights[k]
        )?;
    }
    Ok(())
}

fn perception_train(mut config: Config, args: TrainArgs) -> Result<()> {
    if let Some(p) = args.preset {
        config.perception.preset = p;
    }
    if let Some(s) = args.steps {
        config.perception.train_steps = s;
    }
    config.validate()?;
    latentdrive_perception::encoder::set_threads(config.perception.threads);
    crate::progress!(
        "configuration:\n{}",
        toml_section("perception", &config.perception)
    );
    let bar = progress_bar(config.perception.train_steps, "train");
    let report = latentdrive_perception::train::train(
        &config.perception,
        &args.data,
        &args.out,
        args.resume,
        args.init.as_deref(),
        |p| {
            bar.set_position(p.step);
            if p.step % 10 == 0 {
                bar.set_message(format!("loss {:.4}", p.loss));
            }
        },
    )
    .with_context(|| {
        format!(
            "training on {} into {}",
            args.data.display(),
            args.out.display()
        )
    })?;
    bar.finish_and_clear();
    // The configuration goes with the model.
    std::fs::write(args.out.join("config.toml"), config.to_toml())
        .with_context(|| format!("writing {}", args.out.join("config.toml").display()))?;
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!(
            "trained {} steps in {:.0} s ({:.2} s/step), final loss {:.4}; validation mIoU {:.3} (seen weather), {:.3} (held out); model in {}",
            report.steps,
            report.seconds,
            report.seconds_per_step,
            report.final_loss,
            report.val_seen.miou,
            report.val_held_out.miou,
            args.out.display()
        )?;
    }
    Ok(())
}

fn toml_section<T: serde::Serialize>(name: &str, value: &T) -> String {
    let mut table = toml::Table::new();
    if let Ok(toml::Value::Table(t)) = toml::Value::try_from(value) {
        table.insert(name.to_string(), toml::Value::Table(t));
    }
    toml::to_string(&table).unwrap_or_default()
}

fn perception_eval(config: Config, args: EvalArgs) -> Result<()> {
    latentdrive_perception::encoder::set_threads(config.perception.threads);
    let (model, manifest) = latentdrive_perception::train::load_model(&args.model)?;
    let data = latentdrive_perception::dataset::read_dataset(&args.data)?;
    let held_out = manifest
        .dataset
        .as_ref()
        .map_or(config.perception.held_out_weather.clone(), |s| {
            s.held_out_weather.clone()
        });
    let device = latentdrive_perception::encoder::device();
    let report = latentdrive_perception::eval::evaluate(&model, &data.frames, &held_out, &device);
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        for (name, split) in [
            ("seen weather", &report.seen),
            ("held-out weather", &report.held_out),
        ] {
            crate::outln!(
                "{name}: {} frames, mIoU {:.3}, pixel accuracy {:.3}",
                split.frames,
                split.miou,
                split.pixel_acc
            )?;
            for (class, iou) in &split.iou {
                crate::outln!("  {class:<13} {iou:.3}")?;
            }
        }
    }
    Ok(())
}

fn perception_bench(config: Config, args: PerceptionBenchArgs) -> Result<()> {
    let presets = args
        .presets
        .iter()
        .map(|p| p.parse::<Preset>().map_err(anyhow::Error::msg))
        .collect::<Result<Vec<_>>>()?;
    latentdrive_perception::encoder::set_threads(config.perception.threads);
    let threads = rayon_threads();
    let report = latentdrive_perception::bench::bench(&presets, threads, args.scale);
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!("{} threads", report.threads)?;
        for (name, b) in &report.presets {
            crate::outln!(
                "{name:<5} encode {:.2} ms/image (batch 1), {:.2} ms/image (batch 16); train step {:.3} s (batch 16)",
                b.encode_ms_per_image_batch1,
                b.encode_ms_per_image_batch16,
                b.train_step_seconds_batch16
            )?;
        }
    }
    Ok(())
}

fn rayon_threads() -> usize {
    latentdrive_perception::encoder::threads()
}

/// A flag set by Ctrl-C or SIGTERM: every service stops cleanly (actors flush, the learner
/// checkpoints, the replay service snapshots).
pub fn shutdown_flag() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    if let Err(e) = ctrlc::set_handler(move || f.store(true, std::sync::atomic::Ordering::SeqCst)) {
        tracing::warn!(error = %e, "no signal handler: stop with SIGKILL only");
    }
    flag
}

fn apply_net(config: &mut Config, net: &NetArgs) -> Result<()> {
    if !net.connect.is_empty() {
        config.net.connect = net.connect.clone();
        config.net.mode = NetMode::Client;
    }
    if !net.listen.is_empty() {
        config.net.listen = net.listen.clone();
    }
    if let Some(m) = &net.mode {
        config.net.mode = match m.as_str() {
            "peer" => NetMode::Peer,
            "client" => NetMode::Client,
            "router" => NetMode::Router,
            other => {
                anyhow::bail!("unknown zenoh mode `{other}` (expected peer, client or router)")
            }
        };
    }
    if let Some(r) = &net.run {
        config.run.name = r.clone();
    }
    if let Some(d) = &net.run_dir {
        config.run.dir = d.display().to_string();
    }
    if let Some(u) = &net.user {
        config.net.user = u.clone();
    }
    if let Some(p) = &net.password {
        config.net.password = p.clone();
    }
    config.validate()?;
    Ok(())
}

fn print_start(role: &str, config: &Config) {
    tracing::info!(role, run = %config.run.name, "starting");
    eprintln!("configuration:\n{}", config.to_toml());
}

fn replay(mut config: Config, args: RoleArgs) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    print_start("replay", &config);
    let status = latentdrive_replay::service::run(&config, &args.id, shutdown_flag())?;
    eprintln!(
        "replay stopped: {} transitions held, {} accepted",
        status.table.size, status.env_steps
    );
    Ok(())
}

fn learner(mut config: Config, args: LearnerArgs) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    latentdrive_perception::encoder::set_threads(config.learner.threads);
    print_start("learner", &config);
    let status = latentdrive_learner::service::run(
        &config,
        &args.id,
        args.resume,
        args.max_updates,
        shutdown_flag(),
    )?;
    eprintln!(
        "learner stopped after {} updates (weights version {})",
        status.updates, status.weights_version
    );
    Ok(())
}

fn actor(mut config: Config, args: ActorArgs) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    if let Some(n) = args.envs {
        config.actor.envs = n;
        config.validate()?;
    }
    latentdrive_perception::encoder::set_threads(config.perception.threads);
    let id = actor_id(&args.id)?;
    print_start("actor", &config);
    let status =
        latentdrive_actor::service::run(&config, id, args.actors, args.max_steps, shutdown_flag())?;
    eprintln!(
        "actor {} stopped after {} steps, {} episodes",
        id, status.env_steps, status.episodes
    );
    Ok(())
}

/// An actor id from `--id`: a number, or `auto` (a stable hash of the host name, so that
/// replicas started from one command line, each in its own container, get distinct ids).
pub fn actor_id(arg: &str) -> Result<u32> {
    if arg == "auto" {
        let host = std::fs::read_to_string("/etc/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .or_else(|| std::env::var("HOSTNAME").ok())
            .context("--id auto: no host name in /etc/hostname or $HOSTNAME")?;
        return Ok(hostname_actor_id(&host));
    }
    arg.parse()
        .with_context(|| format!("--id `{arg}`: expected a number or `auto`"))
}

/// FNV-1a of the host name, kept below 2^31 (ids print as plain numbers everywhere).
pub fn hostname_actor_id(host: &str) -> u32 {
    let mut h: u32 = 0x811c_9dc5;
    for b in host.bytes() {
        h = (h ^ b as u32).wrapping_mul(0x0100_0193);
    }
    h & 0x7fff_ffff
}

fn train(mut config: Config, args: TrainCmdArgs) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    if let Some(k) = args.actors {
        config.run.actors = k;
    }
    if let Some(n) = args.max_steps {
        config.run.max_steps = n;
    }
    config.validate()?;
    crate::progress!("configuration:\n{}", config.to_toml());
    let opts = crate::train::TrainOptions {
        in_process: args.in_process,
        resume: args.resume,
        label: None,
    };
    let summary = crate::train::train(config.clone(), opts, shutdown_flag())?;
    crate::progress!(
        "trained: {} environment steps, {} episodes, {} updates in {:.0} s; success over the last 100 episodes {:.0}%",
        summary.env_steps,
        summary.episodes,
        summary.updates,
        summary.seconds,
        summary.recent_success_rate * 100.0
    );
    if let Some(ck) = &summary.checkpoint {
        crate::progress!("final checkpoint: {ck}");
        if args.eval_episodes > 0 {
            eval(
                config,
                PolicyEvalArgs {
                    checkpoint: ck.into(),
                    world: WorldArgs {
                        track: None,
                        weather: None,
                    },
                    episodes: Some(args.eval_episodes),
                    json: false,
                    record: None,
                    strip: None,
                    strip_frames: 8,
                },
            )?;
        }
    }
    Ok(())
}

/// A policy folder's Q-network and the configuration it was trained with.
fn load_policy(
    path: &std::path::Path,
    fallback: &Config,
) -> Result<(latentdrive_learner::qnet::QPolicy, Config)> {
    let mut dir = path.to_path_buf();
    if !dir.join("online.safetensors").exists() {
        // A run folder: its newest checkpoint.
        let mut run_cfg = fallback.clone();
        run_cfg.run.dir = path.display().to_string();
        dir = latentdrive_learner::service::checkpoints(&run_cfg)
            .pop()
            .with_context(|| {
                format!(
                    "{}: no online.safetensors and no checkpoint under learner/checkpoints",
                    path.display()
                )
            })?;
    }
    let cfg = match Config::load(&dir.join("config.toml")) {
        Ok(c) => c,
        Err(_) => fallback.clone(),
    };
    let weights = dir.join("online.safetensors");
    let bytes =
        std::fs::read(&weights).with_context(|| format!("reading {}", weights.display()))?;
    let policy = latentdrive_learner::qnet::QPolicy::from_bytes(&bytes, cfg.sim.actions.len())
        .with_context(|| format!("loading {}", weights.display()))?;
    Ok((policy, cfg))
}

/// A policy folder's policy, the encoder it was trained with, and its configuration (its own
/// action set, reward and encoder, with the caller's `[eval]` section).
fn load_policy_and_encoder(
    config: &Config,
    checkpoint: &std::path::Path,
) -> Result<(
    latentdrive_learner::qnet::QPolicy,
    latentdrive_perception::LatentEncoder,
    Config,
)> {
    let (policy, mut cfg) = load_policy(checkpoint, config)?;
    cfg.eval = config.eval.clone();
    latentdrive_perception::encoder::set_threads(config.perception.threads);
    let encoder_dir = std::path::Path::new(&cfg.actor.encoder);
    let encoder = latentdrive_perception::LatentEncoder::load(encoder_dir).with_context(|| {
        format!(
            "loading the encoder the policy was trained with ({})",
            encoder_dir.display()
        )
    })?;
    Ok((policy, encoder, cfg))
}

/// Greedy evaluation of a policy folder (checkpoint, run folder or shipped policy) with the
/// encoder and action set it was trained with; `bar`: show a progress bar (on a terminal).
pub fn evaluate_checkpoint(
    config: &Config,
    checkpoint: &std::path::Path,
    track: latentdrive_common::config::TrackKind,
    weather: latentdrive_common::config::Weather,
    episodes: usize,
    record: Option<&std::path::Path>,
    bar: bool,
) -> Result<latentdrive_actor::eval::EvalReport> {
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    let (policy, encoder, cfg) = load_policy_and_encoder(config, checkpoint)?;
    let gpu = Gpu::new()?;
    let bar = if bar {
        progress_bar(episodes as u64, "eval")
    } else {
        ProgressBar::hidden()
    };
    let report = latentdrive_actor::eval::evaluate(
        &cfg,
        &policy,
        &encoder,
        track,
        weather,
        episodes,
        record,
        gpu,
        |k| bar.set_position(k as u64),
    )?;
    bar.finish_and_clear();
    Ok(report)
}

fn eval(config: Config, args: PolicyEvalArgs) -> Result<()> {
    let track = args.world.track.unwrap_or(config.sim.track);
    let weather = args.world.weather.unwrap_or(config.sim.weather);
    let episodes = args.episodes.unwrap_or(config.eval.episodes as usize);
    let report = evaluate_checkpoint(
        &config,
        &args.checkpoint,
        track,
        weather,
        episodes,
        args.record.as_deref(),
        true,
    )?;
    if let Some(path) = &args.strip {
        write_eval_strip(
            &config,
            &args.checkpoint,
            track,
            weather,
            args.strip_frames,
            path,
        )?;
        eprintln!(
            "picture strip of episode seed {} in {}",
            config.eval.seed,
            path.display()
        );
    }
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        crate::outln!(
            "{} episodes on {} / {}: success {:.1}%, own lane {:.1}% of steps, mean |Δsteer| {:.3}, mean return {:.1}, crashes {:.1}%",
            report.episodes,
            report.track,
            report.weather,
            report.success_rate * 100.0,
            report.own_lane_fraction * 100.0,
            report.mean_abs_dsteer,
            report.mean_return,
            report.crash_rate * 100.0
        )?;
    }
    Ok(())
}

/// Height of the steering gauge under each frame of a picture strip.
const GAUGE_HEIGHT: u32 = 20;

/// A `width × GAUGE_HEIGHT` RGB gauge: a grey track, a centre tick, and a blue bar from the
/// centre to `steer / full_scale` of the half-width (right of centre: steering right).
fn steering_gauge(steer: f32, full_scale: f32, width: u32) -> Vec<u8> {
    let mut img = vec![235u8; (width * GAUGE_HEIGHT * 3) as usize];
    let centre = width as f32 / 2.0;
    let end = centre + (steer / full_scale.max(1e-6)).clamp(-1.0, 1.0) * (centre - 2.0);
    let (lo, hi) = if end < centre {
        (end, centre)
    } else {
        (centre, end)
    };
    for y in 4..GAUGE_HEIGHT - 4 {
        for x in 0..width {
            let xf = x as f32 + 0.5;
            let colour = if (xf - centre).abs() < 1.0 {
                [40, 40, 40]
            } else if xf >= lo && xf <= hi {
                [30, 90, 200]
            } else {
                continue;
            };
            let at = ((y * width + x) * 3) as usize;
            img[at..at + 3].copy_from_slice(&colour);
        }
    }
    img
}

/// The picture strip of `latentdrive eval --strip`: the first evaluation episode, `frames`
/// evenly spaced frames, each RGB above labels above its steering gauge.
fn write_eval_strip(
    config: &Config,
    checkpoint: &std::path::Path,
    track: TrackKind,
    weather: latentdrive_common::config::Weather,
    frames: u32,
    path: &std::path::Path,
) -> Result<()> {
    let (policy, encoder, cfg) = load_policy_and_encoder(config, checkpoint)?;
    let every = cfg.sim.max_episode_steps.div_ceil(frames);
    let (shots, last) = latentdrive_actor::eval::drive_snapshots(
        &cfg,
        &policy,
        &encoder,
        track,
        weather,
        cfg.eval.seed,
        every,
        Gpu::new()?,
    )?;
    let full_scale = cfg.sim.actions.iter().fold(0.0f32, |m, a| m.max(a.abs()));
    let columns: Vec<Vec<u8>> = shots
        .iter()
        .map(|s| {
            let labels = colorize(&s.labels);
            let gauge = steering_gauge(s.steer, full_scale, IMAGE_SIZE);
            vstack(
                &[
                    (&s.rgb, IMAGE_SIZE),
                    (&labels, IMAGE_SIZE),
                    (&gauge, GAUGE_HEIGHT),
                ],
                IMAGE_SIZE,
                2,
            )
            .0
        })
        .collect();
    let height = IMAGE_SIZE * 2 + GAUGE_HEIGHT + 4;
    let refs: Vec<(&[u8], u32)> = columns.iter().map(|c| (c.as_slice(), IMAGE_SIZE)).collect();
    let (img, width) = hstack(&refs, height, 2);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    write_rgb_png(path, width, height, &img)?;
    tracing::info!(
        steps = last.step,
        crashed = last.crashed,
        "picture strip: {} frames",
        shots.len()
    );
    Ok(())
}

fn experiment(config: Config, args: ExperimentArgs) -> Result<()> {
    let plan = crate::experiment::load_plan(&args.plan)?;
    let results = if args.report_only {
        crate::experiment::report(&plan)?
    } else {
        crate::experiment::run(&config, &plan, args.jobs, shutdown_flag())?
    };
    crate::outln!(
        "{} runs; results in {}/results.md and results.csv",
        results.len(),
        plan.dir
    )?;
    if let Ok(md) = std::fs::read_to_string(std::path::Path::new(&plan.dir).join("results.md")) {
        crate::outln!("{md}")?;
    }
    Ok(())
}

fn monitor(mut config: Config, args: MonitorArgs) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    let once = args.once_after.map(std::time::Duration::from_secs_f64);
    crate::monitor::run(&config, once, shutdown_flag())
}

fn router(mut config: Config, args: RouterArgs) -> Result<()> {
    config.net.mode = NetMode::Router;
    config.net.listen = args.listen;
    config.net.connect = args.connect;
    config.validate()?;
    let session = latentdrive_common::net::open(&config.net).context("starting the router")?;
    tracing::info!(
        zid = %session.zid(),
        listen = ?config.net.listen,
        connect = ?config.net.connect,
        "router up"
    );
    eprintln!(
        "router {} listening on {}",
        session.zid(),
        config.net.listen.join(", ")
    );
    let stop = shutdown_flag();
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    use zenoh::Wait;
    session.close().wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

fn status(mut config: Config, args: StatusArgs) -> Result<()> {
    use latentdrive_common::keys::{Keys, Role};
    use zenoh::Wait;
    apply_net(&mut config, &args.net)?;
    let role = Role::from_name(&args.role)
        .filter(|r| *r != Role::Monitor)
        .with_context(|| {
            format!(
                "unknown role `{}` (expected actor, replay, learner or trainer)",
                args.role
            )
        })?;
    let id = if role == Role::Actor {
        actor_id(&args.id)?.to_string()
    } else {
        args.id.clone()
    };
    let keys = Keys::new(&config.run.name).context("run name")?;
    let key = keys.status(role, &id);
    let timeout = std::time::Duration::from_secs_f64(args.timeout.max(0.1));
    // Unlike the roles, give up on the router after the timeout (a refused or absent router
    // is an unhealthy answer, not a wait).
    let session = match latentdrive_common::net::open_within(&config.net, timeout) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(1);
        }
    };
    let replies = session
        .get(&key)
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
    let answer = replies
        .recv_timeout(timeout + std::time::Duration::from_millis(500))
        .ok()
        .flatten()
        .and_then(|r| r.into_result().ok())
        .map(|s| s.payload().to_bytes().to_vec());
    let _ = session.close().wait();
    match answer {
        Some(body) => {
            crate::outln!("{}", String::from_utf8_lossy(&body))?;
            Ok(())
        }
        None => {
            eprintln!("no answer on {key} within {:.1} s", timeout.as_secs_f64());
            std::process::exit(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actor_ids_parse_or_derive_from_the_host_name() {
        assert_eq!(actor_id("7").unwrap(), 7);
        assert!(actor_id("seven").is_err());
        // FNV-1a, by hand: distinct containers get distinct, stable ids below 2^31.
        let a = hostname_actor_id("3f2a9c1b7d4e");
        assert_eq!(a, hostname_actor_id("3f2a9c1b7d4e"));
        assert_ne!(a, hostname_actor_id("3f2a9c1b7d4f"));
        assert!(a < 1 << 31);
        assert_eq!(hostname_actor_id(""), 0x811c_9dc5 & 0x7fff_ffff);
        assert_eq!(hostname_actor_id("a"), 0xe40c_292c & 0x7fff_ffff);
    }
}
