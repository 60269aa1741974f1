//! The subcommands, each a thin layer over a crate's library.

use crate::cli::{
    BenchArgs, Cli, CollectArgs, Command, DemoArgs, EvalArgs, PerceptionBenchArgs, PerceptionCommand,
    RenderArgs, SimCommand, TrainArgs, WorldArgs,
};
use latentdrive_perception::Preset;
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use latentdrive_common::classes::colorize;
use latentdrive_common::config::{Config, TrackKind};
use latentdrive_common::image::{hstack, vstack, write_rgb_png};
use latentdrive_sim::tools::{self, pursuit_action};
use latentdrive_sim::{Gpu, IMAGE_SIZE, Scenario, VecEnv};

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
    println!(
        "wrote {} frames of {} / {} / seed {} to {}",
        written.len() / 2,
        scenario.track,
        scenario.weather,
        scenario.seed,
        args.out.display()
    );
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
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} envs on {}: {:.0} rendered steps/s, {:.0} physics-only steps/s, {:.0} triangles per view ({})",
            report.envs,
            report.track,
            report.steps_per_sec,
            report.physics_steps_per_sec,
            report.triangles_per_view,
            report.adapter
        );
    }
    Ok(())
}

fn demo(mut config: Config, args: DemoArgs) -> Result<()> {
    if let Some(w) = args.weather {
        config.sim.weather = w;
    }
    println!("configuration:\n{}", config.to_toml());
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
    println!(
        "{:<11} {:>6} {:>8} {:>8} {:>9}",
        "track", "steps", "return", "crashed", "distance"
    );
    for row in rows {
        println!("{row}");
    }
    println!(
        "picture strips (RGB above labels) in {}",
        args.out.display()
    );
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
    println!(
        "recorded {} frames ({} of training weather) from {} episodes, {} steps, into {}",
        s.frames,
        s.train_frames,
        summary.episodes,
        summary.steps,
        args.out.display()
    );
    println!("class frequency / loss weight over the training split:");
    for (k, class) in latentdrive_common::Class::ALL.iter().enumerate() {
        println!("  {:>2} {:<13} {:>8.5} {:>8.5}", class.id(), class.name(), s.class_frequency[k], s.class_weights[k]);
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
    println!("configuration:\n{}", toml_section("perception", &config.perception));
    let bar = progress_bar(config.perception.train_steps, "train");
    let report = latentdrive_perception::train::train(&config.perception, &args.data, &args.out, args.resume, |p| {
        bar.set_position(p.step);
        if p.step % 10 == 0 {
            bar.set_message(format!("loss {:.4}", p.loss));
        }
    })
    .with_context(|| format!("training on {} into {}", args.data.display(), args.out.display()))?;
    bar.finish_and_clear();
    // The configuration goes with the model.
    std::fs::write(args.out.join("config.toml"), config.to_toml())
        .with_context(|| format!("writing {}", args.out.join("config.toml").display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "trained {} steps in {:.0} s ({:.2} s/step), final loss {:.4}; validation mIoU {:.3} (seen weather), {:.3} (held out); model in {}",
            report.steps,
            report.seconds,
            report.seconds_per_step,
            report.final_loss,
            report.val_seen.miou,
            report.val_held_out.miou,
            args.out.display()
        );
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
        .map_or(config.perception.held_out_weather.clone(), |s| s.held_out_weather.clone());
    let device = latentdrive_perception::encoder::device();
    let report = latentdrive_perception::eval::evaluate(&model, &data.frames, &held_out, &device);
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        for (name, split) in [("seen weather", &report.seen), ("held-out weather", &report.held_out)] {
            println!("{name}: {} frames, mIoU {:.3}, pixel accuracy {:.3}", split.frames, split.miou, split.pixel_acc);
            for (class, iou) in &split.iou {
                println!("  {class:<13} {iou:.3}");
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
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{} threads", report.threads);
        for (name, b) in &report.presets {
            println!(
                "{name:<5} encode {:.2} ms/image (batch 1), {:.2} ms/image (batch 16); train step {:.3} s (batch 16)",
                b.encode_ms_per_image_batch1, b.encode_ms_per_image_batch16, b.train_step_seconds_batch16
            );
        }
    }
    Ok(())
}

fn rayon_threads() -> usize {
    latentdrive_perception::encoder::threads()
}
