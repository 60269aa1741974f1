//! The subcommands, each a thin layer over a crate's library.

use crate::cli::{
    ActorArgs, BenchArgs, BenchCommand, Cli, CollectArgs, Command, DemoArgs, EvalArgs,
    ExperimentArgs, LearnerArgs, MonitorArgs, NetArgs, PerceptionBenchArgs, PerceptionCommand,
    PolicyEvalArgs, RenderArgs, RoleArgs, RouterArgs, SimCommand, StatusArgs, TrainArgs,
    TrainCmdArgs, WorldArgs,
};
use crate::evaluate::{Driver, write_strip};
use crate::progress::Progress;
use crate::roles::RoleSpec;
use anyhow::{Context, Result};
use latentdrive_actor::eval::EvalReport;
use latentdrive_common::classes::colorize;
use latentdrive_common::config::{Config, TrackKind};
use latentdrive_common::config::{NetMode, PerceptionInput};
use latentdrive_common::image::{hstack, vstack, write_rgb_png};
use latentdrive_common::keys::Role;
use latentdrive_common::status::RoleStatus;
use latentdrive_perception::Preset;
use latentdrive_sim::tools::{self, pursuit_action};
use latentdrive_sim::{Gpu, IMAGE_SIZE, Scenario, VecEnv};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// How the command line asked to be told things.
#[derive(Clone, Copy, Debug, Default)]
pub struct Telling {
    /// `--print-config`: the whole configuration at start-up.
    pub print_config: bool,
    /// `-v`: debug logs (child processes too).
    pub verbose: bool,
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    let config = load_config(&cli)?;
    // A configuration names its run; without one (and without --run) the monitor and `status`
    // look for the run live on the network.
    let config_given = cli.config.is_some();
    let tell = Telling {
        print_config: cli.print_config,
        verbose: cli.verbose,
    };
    match cli.command {
        Command::Sim(SimCommand::Render(args)) => sim_render(config, args),
        Command::Sim(SimCommand::Bench(args)) => sim_bench(config, args),
        Command::Demo(args) => demo(config, args, tell),
        Command::Collect(args) => collect(config, args),
        Command::Perception(PerceptionCommand::Train(args)) => perception_train(config, args, tell),
        Command::Perception(PerceptionCommand::Eval(args)) => perception_eval(config, args),
        Command::Perception(PerceptionCommand::Bench(args)) => perception_bench(config, args),
        Command::Train(args) => train(config, args, tell),
        Command::Replay(args) => replay(config, args, tell),
        Command::Learner(args) => learner(config, args, tell),
        Command::Actor(args) => actor(config, args, tell),
        Command::Eval(args) => eval(config, args),
        Command::Bench(BenchCommand::Learner(args)) => crate::bench::learner(&config, args.json),
        Command::Bench(BenchCommand::Replay(args)) => crate::bench::replay(config, args),
        Command::Bench(BenchCommand::Weights(args)) => crate::bench::weights(config, args),
        Command::Bench(BenchCommand::Loop(args)) => crate::bench::loop_::run(&config, args),
        Command::Bench(BenchCommand::Scale(args)) => crate::bench::scale::run(&config, args),
        Command::Bench(BenchCommand::Soak(args)) => crate::bench::soak::run(&config, args),
        Command::Experiment(args) => experiment(config, args),
        Command::Monitor(args) => monitor(config, args, config_given),
        Command::Router(args) => router(config, args),
        Command::Status(args) => status(config, args, config_given),
        Command::Scaling(args) => scaling(config, args),
    }
}

fn scaling(config: Config, args: crate::cli::ScalingArgs) -> Result<()> {
    let report = crate::scaling::run(&config, &args.plan, &args.rates, &args.out)?;
    if args.json {
        return crate::outln!("{}", serde_json::to_string(&report)?);
    }
    crate::outln!(
        "{} (actor {:.0} env steps/s, learner {:.0} updates/s of {})",
        report.rates.machine,
        report.rates.actor_env_steps_per_sec,
        report.rates.learner_updates_per_sec,
        report.rates.batch
    )?;
    crate::outln!(
        "| actors | flat out: samples/insert | env steps/s | minutes to 95 % | pace set by | fixed 512: minutes |"
    )?;
    crate::outln!("| --- | --- | --- | --- | --- | --- |")?;
    for (f, p) in report.flat_out.iter().zip(&report.fixed_512) {
        crate::outln!(
            "| {} | {:.0}{} | {:.0} | {:.2} | {} | {:.2} |",
            f.actors,
            f.samples_per_insert,
            if f.extrapolated {
                " (outside the study)"
            } else {
                ""
            },
            f.env_steps_per_sec,
            f.minutes_to_95,
            f.bound.short(),
            p.minutes_to_95
        )?;
    }
    if let Some(s) = report.speedup_1_to_8 {
        crate::outln!(
            "1 → 8 actors: {s:.2}× sooner; figure: {}",
            args.out.display()
        )?;
    }
    Ok(())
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
        config.sim.tracks.clear();
    }
    if let Some(w) = world.weather {
        config.sim.weather = w;
    }
}

fn sim_render(mut config: Config, args: RenderArgs) -> Result<()> {
    apply_world(&mut config, &args.world);
    let gpu = Gpu::new()?;
    let scenario = Scenario::from_config(&config.sim, args.seed);
    let bar = Progress::new(args.frames as u64, "render");
    let written = tools::render_drive(&config.sim, scenario, args.frames, &args.out, gpu, |k| {
        bar.set(k as u64)
    })
    .with_context(|| format!("rendering into {}", args.out.display()))?;
    bar.finish();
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
    let bar = Progress::new(args.steps as u64, "bench");
    let report = tools::bench(&config.sim, args.envs, args.steps, gpu, |k| {
        bar.set(k as u64)
    })?;
    bar.finish();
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

fn demo(mut config: Config, args: DemoArgs, tell: Telling) -> Result<()> {
    if let Some(w) = args.weather {
        config.sim.weather = w;
    }
    if tell.print_config {
        crate::progress!("configuration:\n{}", config.to_toml());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let gpu = Gpu::new()?;
    let cfg = &config.sim;
    let steps = cfg.max_episode_steps as usize;
    let snapshots = 8;
    let every = steps.div_ceil(snapshots);
    let bar = Progress::new((steps * TrackKind::ALL.len()) as u64, "drive");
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
            bar.set((k * steps + t + 1) as u64);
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
    bar.finish();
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
    let bar = Progress::new(config.collect.episodes as u64, "collect");
    let summary = latentdrive_perception::collect::collect(
        &config.sim,
        &config.collect,
        &config.perception.held_out_weather,
        &args.out,
        gpu,
        |done| bar.set(done),
    )
    .with_context(|| format!("collecting into {}", args.out.display()))?;
    bar.finish();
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

fn perception_train(mut config: Config, args: TrainArgs, tell: Telling) -> Result<()> {
    if let Some(p) = args.preset {
        config.perception.preset = p;
    }
    if let Some(s) = args.steps {
        config.perception.train_steps = s;
    }
    config.validate()?;
    latentdrive_perception::encoder::set_threads(config.perception.threads);
    if tell.print_config {
        crate::progress!(
            "configuration:\n{}",
            toml_section("perception", &config.perception)
        );
    }
    let bar = Progress::new(config.perception.train_steps, "train");
    let report = latentdrive_perception::train::train(
        &config.perception,
        &args.data,
        &args.out,
        args.resume,
        args.init.as_deref(),
        |p| bar.set(p.step),
    )
    .with_context(|| {
        format!(
            "training on {} into {}",
            args.data.display(),
            args.out.display()
        )
    })?;
    bar.finish();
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
    use latentdrive_perception::{eval, train};
    latentdrive_perception::encoder::set_threads(config.perception.threads);
    let (model, manifest) = train::load_model(&args.model)
        .with_context(|| format!("loading the model {}", args.model.display()))?;
    let ceiling = match &args.ceiling {
        Some(dir) => {
            let (m, mf) = train::load_model(dir)
                .with_context(|| format!("loading the ceiling model {}", dir.display()))?;
            anyhow::ensure!(
                mf.reads == PerceptionInput::Labels,
                "{}: not a label autoencoder (it reads the camera); train one with \
                 perception.input = \"labels\" (config/encoder-ceiling.toml)",
                dir.display()
            );
            Some((dir, m))
        }
        None => None,
    };
    let data = latentdrive_perception::dataset::read_dataset(&args.data)
        .with_context(|| format!("reading {}", args.data.display()))?;
    let held_out = manifest
        .dataset
        .as_ref()
        .map_or(config.perception.held_out_weather.clone(), |s| {
            s.held_out_weather.clone()
        });
    let device = latentdrive_perception::encoder::device();
    let total = data.frames.len() * if ceiling.is_some() { 2 } else { 1 };
    let bar = Progress::new(total as u64, "frames");
    let mut report = eval::evaluate(
        &model,
        manifest.reads,
        &data.frames,
        &held_out,
        &device,
        |k| bar.set(k as u64),
    );
    if let Some((dir, m)) = &ceiling {
        let all: Vec<_> = data.frames.iter().collect();
        let n = data.frames.len();
        let c = eval::confusion(m, PerceptionInput::Labels, &all, 16, &device, |k| {
            bar.set((n + k) as u64)
        });
        report.ceiling = Some(eval::Ceiling {
            model: dir.display().to_string(),
            report: c.report(n),
        });
    }
    bar.finish();
    if let Some(dir) = &args.grids {
        for path in train::weather_grids(&model, manifest.reads, &data.frames, dir)? {
            tracing::info!(grid = %path.display(), "written");
        }
    }
    if args.json {
        crate::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        print_iou_table(&report)?;
    }
    Ok(())
}

/// `perception eval`'s table: one row per class, one column per weather (held-out ones marked
/// *), then the seen and held-out splits and the ceiling when there is one.
fn print_iou_table(report: &latentdrive_perception::eval::EvalReport) -> Result<()> {
    let mut cols: Vec<(String, &latentdrive_perception::eval::SplitReport)> = report
        .by_weather
        .iter()
        .map(|(w, r)| {
            let held = report.held_out_weather.iter().any(|h| h.name() == w);
            (format!("{w}{}", if held { "*" } else { "" }), r)
        })
        .collect();
    cols.push(("seen".into(), &report.seen));
    cols.push(("held out*".into(), &report.held_out));
    if let Some(c) = &report.ceiling {
        cols.push(("ceiling".into(), &c.report));
    }
    let head: Vec<&str> = cols.iter().map(|(n, _)| n.as_str()).collect();
    crate::outln!("| class | {} |", head.join(" | "))?;
    crate::outln!("| --- |{}", " --- |".repeat(cols.len()))?;
    let cell = |r: &latentdrive_perception::eval::SplitReport, class: &str| {
        r.iou
            .get(class)
            .map_or("—".to_string(), |v| format!("{v:.3}"))
    };
    for class in latentdrive_common::Class::ALL {
        let row: Vec<String> = cols.iter().map(|(_, r)| cell(r, class.name())).collect();
        crate::outln!("| {} | {} |", class.name(), row.join(" | "))?;
    }
    let row = |f: &dyn Fn(&latentdrive_perception::eval::SplitReport) -> String| {
        cols.iter()
            .map(|(_, r)| f(r))
            .collect::<Vec<_>>()
            .join(" | ")
    };
    crate::outln!(
        "| **mean IoU** | {} |",
        row(&|r| format!("**{:.3}**", r.miou))
    )?;
    crate::outln!(
        "| pixel accuracy | {} |",
        row(&|r| format!("{:.3}", r.pixel_acc))
    )?;
    crate::outln!("| frames | {} |", row(&|r| r.frames.to_string()))?;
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
                "{name:<5} encode {:.2} ms/image (batch 1), {:.2} ms/image (batch 16) [burn's forward: {:.2}, {:.2}]; train step {:.3} s (batch 16)",
                b.encode_ms_per_image_batch1,
                b.encode_ms_per_image_batch16,
                b.burn_encode_ms_per_image_batch1,
                b.burn_encode_ms_per_image_batch16,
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

/// One line saying what starts; the whole configuration with `--print-config`.
fn print_start(spec: &RoleSpec, config: &Config, tell: Telling) {
    let net = if config.net.connect.is_empty() {
        format!("{:?}", config.net.mode).to_lowercase()
    } else {
        format!("connecting to {}", config.net.connect.join(", "))
    };
    eprintln!(
        "{} {} of run `{}` ({net}), run folder {}",
        spec.role, spec.id, config.run.name, config.run.dir
    );
    if tell.print_config {
        eprintln!("configuration:\n{}", config.to_toml());
    }
}

fn replay(mut config: Config, args: RoleArgs, tell: Telling) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    let spec = RoleSpec::new(Role::Replay, &args.id);
    print_start(&spec, &config, tell);
    if let RoleStatus::Replay(status) = spec.run(&config, shutdown_flag())? {
        eprintln!(
            "replay stopped: {} transitions held, {} accepted",
            status.table.size, status.env_steps
        );
    }
    Ok(())
}

fn learner(mut config: Config, args: LearnerArgs, tell: Telling) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    latentdrive_perception::encoder::set_threads(config.learner.threads);
    let spec = RoleSpec {
        resume: args.resume,
        limit: args.max_updates,
        ..RoleSpec::new(Role::Learner, &args.id)
    };
    print_start(&spec, &config, tell);
    if let RoleStatus::Learner(status) = spec.run(&config, shutdown_flag())? {
        eprintln!(
            "learner stopped after {} updates (weights version {})",
            status.updates, status.weights_version
        );
    }
    Ok(())
}

fn actor(mut config: Config, args: ActorArgs, tell: Telling) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    if let Some(n) = args.envs {
        config.actor.envs = n;
        config.validate()?;
    }
    let spec = RoleSpec {
        actors: args.actors,
        limit: args.max_steps,
        ..RoleSpec::new(Role::Actor, actor_id(&args.id)?)
    };
    print_start(&spec, &config, tell);
    if let RoleStatus::Actor(status) = spec.run(&config, shutdown_flag())? {
        eprintln!(
            "actor {} stopped after {} steps, {} episodes",
            spec.id, status.env_steps, status.episodes
        );
    }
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

fn train(mut config: Config, args: TrainCmdArgs, tell: Telling) -> Result<()> {
    apply_net(&mut config, &args.net)?;
    if let Some(k) = args.actors {
        config.run.actors = k;
    }
    if let Some(n) = args.max_steps {
        config.run.max_steps = n;
    }
    config.validate()?;
    if tell.print_config {
        crate::progress!("configuration:\n{}", config.to_toml());
    }
    let opts = crate::train::TrainOptions {
        in_process: args.in_process,
        resume: args.resume,
        label: None,
        verbose: tell.verbose,
        quiet: false,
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
            final_evaluation(&config, Path::new(ck), args.eval_episodes)?;
        }
    }
    Ok(())
}

/// `train --eval-episodes N`: N greedy episodes on the trained track, or on each family of a
/// `sim.tracks` mix and the held-out one; one table at the end, written to the run folder as
/// JSON, Markdown and a PNG grid.
fn final_evaluation(config: &Config, checkpoint: &Path, episodes: usize) -> Result<()> {
    let tracks = if config.sim.tracks.is_empty() {
        vec![config.sim.track]
    } else {
        crate::experiment::mix_families(config)
    };
    let weather = config.sim.weather;
    let driver = Driver::load(config, checkpoint)
        .with_context(|| format!("loading the final policy {}", checkpoint.display()))?;
    crate::progress!(
        "greedy evaluation of the final policy: {episodes} episodes on each of {} in {weather}",
        tracks
            .iter()
            .map(|t| t.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let mut reports = Vec::new();
    for track in tracks {
        let progress = driver.progress(episodes);
        reports.push(driver.evaluate(track, weather, episodes, None, &progress)?);
    }
    let run = latentdrive_common::layout::RunDir::new(&config.run.dir);
    let table = final_table(&reports);
    crate::outln!("{table}")?;
    let write = |ext: &str, text: String| {
        let path = run.final_eval(ext);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    write("md", table)?;
    write("json", serde_json::to_string_pretty(&reports)? + "\n")?;
    crate::plots::Grid {
        title: &format!("final policy: greedy success, {episodes} episodes per family"),
        rows: reports.iter().map(|r| r.track.clone()).collect(),
        columns: vec![format!("success, {weather}"), "own lane".into()],
        values: reports
            .iter()
            .map(|r| {
                vec![
                    Some(r.success_rate * 100.0),
                    Some(r.own_lane_fraction * 100.0),
                ]
            })
            .collect(),
    }
    .write(&run.final_eval("png"))?;
    crate::progress!(
        "the table is in {} (and .json, .png)",
        run.final_eval("md").display()
    );
    Ok(())
}

/// The final evaluation as a Markdown table, one row per track family.
fn final_table(reports: &[EvalReport]) -> String {
    let mut out = String::from(
        "| track | weather | episodes | success | own lane | mean \\|Δsteer\\| | return | crashes |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for r in reports {
        out += &format!(
            "| {} | {} | {} | {:.1} % | {:.1} % | {:.3} | {:.1} | {:.1} % |\n",
            r.track,
            r.weather,
            r.episodes,
            r.success_rate * 100.0,
            r.own_lane_fraction * 100.0,
            r.mean_abs_dsteer,
            r.mean_return,
            r.crash_rate * 100.0
        );
    }
    out
}

fn eval(config: Config, args: PolicyEvalArgs) -> Result<()> {
    let track = args.world.track.unwrap_or(config.sim.track);
    let weather = args.world.weather.unwrap_or(config.sim.weather);
    let episodes = args.episodes.unwrap_or(config.eval.episodes as usize);
    let checkpoint = args
        .checkpoint
        .unwrap_or_else(|| latentdrive_policy::folder::GENERAL_POLICY.into());
    let driver = Driver::load(&config, &checkpoint).with_context(|| {
        format!(
            "loading the policy {} (--checkpoint; the default is the shipped general driver, \
             found from the repository root)",
            checkpoint.display()
        )
    })?;
    let progress = driver.progress(episodes);
    let started = std::time::Instant::now();
    let report = driver.evaluate(track, weather, episodes, args.record.as_deref(), &progress)?;
    let timing = EvalTiming::of(&report, started.elapsed());
    if let Some(path) = &args.strip {
        write_strip(&driver, track, weather, args.strip_frames, path)?;
        eprintln!(
            "picture strip of episode seed {} in {}",
            config.eval.seed,
            path.display()
        );
    }
    if args.json {
        let out = TimedEval {
            report: &report,
            timing,
        };
        crate::outln!("{}", serde_json::to_string(&out)?)?;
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
        let f = &report.failures;
        if f.total() > 0 {
            crate::outln!(
                "failed {}: crashed on the inside of a bend {}, on the outside {}, on a straight {}; swinging {}; off the road on the inside {}, on the outside {}, on a straight {}; road ran out {}",
                f.total(),
                f.crash_inside,
                f.crash_outside,
                f.crash_straight,
                f.oscillation,
                f.off_inside,
                f.off_outside,
                f.off_straight,
                f.short
            )?;
        }
        crate::outln!(
            "{} env steps in {:.1} s: {:.0} env steps/s",
            timing.env_steps,
            timing.wall_seconds,
            timing.env_steps_per_sec
        )?;
    }
    Ok(())
}

/// How long an evaluation took: what `eval` reports beside its figures, so that its speed can be
/// reproduced from its own output.
#[derive(Clone, Copy, serde::Serialize)]
struct EvalTiming {
    /// Environment steps driven (rendered, encoded and acted on), all episodes together.
    env_steps: u64,
    /// Wall-clock seconds of the episodes (loading the policy not included).
    wall_seconds: f64,
    env_steps_per_sec: f64,
}

impl EvalTiming {
    fn of(report: &EvalReport, took: std::time::Duration) -> EvalTiming {
        let env_steps = (report.mean_length * report.episodes as f64).round() as u64;
        let wall_seconds = took.as_secs_f64();
        EvalTiming {
            env_steps,
            wall_seconds,
            env_steps_per_sec: env_steps as f64 / wall_seconds.max(1e-9),
        }
    }
}

/// `eval --json`: the report's fields and the timing's, side by side.
#[derive(serde::Serialize)]
struct TimedEval<'a> {
    #[serde(flatten)]
    report: &'a EvalReport,
    #[serde(flatten)]
    timing: EvalTiming,
}

fn experiment(config: Config, args: ExperimentArgs) -> Result<()> {
    let plan = crate::experiment::load_plan(&args.plan)?;
    let results = if args.report_only {
        crate::experiment::report(&plan)?
    } else {
        crate::experiment::run(&config, &plan, args.jobs, &args.only, shutdown_flag())?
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

/// With no endpoint on the command line or in the configuration: a client of the local
/// `latentdrive train`'s router on zenoh's usual port.
fn local_by_default(config: &mut Config) {
    if config.net.connect.is_empty() && config.net.mode == NetMode::Peer {
        config.net.mode = NetMode::Client;
        config.net.connect = vec![format!("tcp/127.0.0.1:{}", crate::train::USUAL_PORT)];
    }
}

fn monitor(mut config: Config, args: MonitorArgs, config_given: bool) -> Result<()> {
    let named = config_given || args.net.run.is_some();
    apply_net(&mut config, &args.net)?;
    local_by_default(&mut config);
    let once = args.once_after.map(std::time::Duration::from_secs_f64);
    anyhow::ensure!(
        !args.json || once.is_some(),
        "--json prints one snapshot: give --once-after S too"
    );
    crate::monitor::run(&config, named, once, args.json, shutdown_flag())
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

fn status(mut config: Config, args: StatusArgs, config_given: bool) -> Result<()> {
    use latentdrive_common::keys::Keys;
    use std::time::{Duration, Instant};
    use zenoh::Wait;
    let named = config_given || args.net.run.is_some();
    apply_net(&mut config, &args.net)?;
    local_by_default(&mut config);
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
    let timeout = Duration::from_secs_f64(args.timeout.max(0.1));
    let deadline = Instant::now() + timeout;
    let stop = shutdown_flag();
    // Unlike the roles, give up on the router after the timeout (a refused or absent router
    // is an unhealthy answer, not a wait).
    let session = latentdrive_common::net::open_until(&config.net, Some(timeout), &stop)?;
    let run = if named {
        config.run.name.clone()
    } else {
        crate::monitor::find_run(&session, &config.net, Some(deadline), &stop)?
    };
    let keys = Keys::new(&run).with_context(|| format!("run name `{run}`"))?;
    let key = keys.status(role, &id);
    let left = deadline
        .saturating_duration_since(Instant::now())
        .max(Duration::from_millis(100));
    let replies = session
        .get(&key)
        .timeout(left)
        .wait()
        .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
    let until = Instant::now() + left + Duration::from_millis(500);
    let mut answer = None;
    while answer.is_none() && Instant::now() < until {
        anyhow::ensure!(
            !stop.load(std::sync::atomic::Ordering::SeqCst),
            "stopped before {key} answered"
        );
        match replies.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(r)) => {
                answer = r
                    .into_result()
                    .ok()
                    .map(|s| s.payload().to_bytes().to_vec());
            }
            Ok(None) => {}
            Err(_) => break,
        }
    }
    let _ = session.close().wait();
    let body = answer
        .with_context(|| format!("no answer on {key} within {:.1} s", timeout.as_secs_f64()))?;
    crate::outln!("{}", String::from_utf8_lossy(&body))?;
    Ok(())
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
