//! The plan, its runs' configurations and the tables, by example.

use super::plan::*;
use super::report::*;
use super::result::*;
use super::run::*;
use latentdrive_actor::eval::EvalReport;
use latentdrive_common::config::{Config, TrackKind, Weather};
use std::path::Path;

#[test]
fn the_spread_over_seeds_is_the_sample_standard_deviation() {
    // The paper's setting, own lane on the right turn, seeds 1–3 of the full study.
    let (m, sd) = mean_std(&[58.93, 88.58, 76.35]);
    assert!((m - 74.62).abs() < 1e-9, "{m}");
    assert!((sd - 14.9005).abs() < 1e-4, "{sd}");
    assert_eq!(mean_std(&[0.7]), (0.7, 0.0));
    assert_eq!(mean_std(&[]), (0.0, 0.0));
}

#[test]
fn results_csv_reads_back_as_its_rows() {
    let dir = std::env::temp_dir().join(format!("ld-results-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let plan = Plan {
        dir: dir.display().to_string(),
        seeds: vec![1],
        tracks: vec![TrainOn::Track(TrackKind::RightTurn)],
        eval_tracks: vec![],
        eval_weathers: default_weathers(),
        eval_episodes: 5,
        max_steps: 1000,
        configs: vec![],
    };
    let eval = EvalReport {
        episodes: 5,
        success_rate: 0.8,
        own_lane_fraction: 0.5,
        mean_abs_dsteer: 0.1,
        mean_return: 400.0,
        crash_rate: 0.2,
        mean_length: 450.0,
        track: "right-turn".into(),
        weather: "clear".into(),
        outcomes: "11110".into(),
        failures: Default::default(),
    };
    let result = RunResult {
        config: "a, b".into(),
        track: "right-turn".into(),
        seed: 3,
        env_steps: 1000,
        max_steps: Some(1000),
        seconds: 60.0,
        steps_to_90: None,
        seconds_to_90: Some(30.0),
        steps_to_95: None,
        seconds_to_95: None,
        evals: vec![eval],
        checkpoint: String::new(),
    };
    write_tables(&plan, &[result]).unwrap();
    let text = std::fs::read_to_string(dir.join("results.csv")).unwrap();
    let rows: Vec<ResultRow> = latentdrive_common::messages::read_csv(&text).unwrap();
    assert_eq!(rows.len(), 1);
    let r = &rows[0];
    assert_eq!(
        (r.config.as_str(), r.seed, r.success_rate),
        ("a, b", 3, 0.8)
    );
    assert_eq!((r.steps_to_90, r.seconds_to_90), (None, Some(30.0)));
    // The header names ResultRow's fields; a configuration name with a comma is quoted.
    assert!(text.starts_with("config,train_track,seed,eval_track,eval_weather,episodes,"));
    assert!(text.contains("\"a, b\",right-turn,3,"), "{text}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn config_names_become_tidy_folder_names() {
    assert_eq!(slug("paper"), "paper");
    assert_eq!(
        slug("shaped, 5 actions, gamma 0.99"),
        "shaped-5-actions-gamma-0-99"
    );
    assert_eq!(
        slug("ape-x (prioritized, double, 3-step)"),
        "ape-x-prioritized-double-3-step"
    );
    assert_eq!(slug("  More Actions (7) "), "more-actions-7");
}

#[test]
fn every_shipped_plan_and_the_best_config_load() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let best = Config::load(&root.join("config/best.toml")).unwrap();
    assert_eq!(best.sim.actions.len(), 5);
    assert!(best.sim.lane_keeping > 0.0 && best.sim.steer_change_penalty > 0.0);
    assert!(
        !best.sim.weathers.contains(&Weather::Sunset),
        "sunset stays held out"
    );
    // The recommended encoder is shipped and loads.
    assert_eq!(best.actor.encoder, "models/encoder-augmented");
    latentdrive_perception::LatentEncoder::load(&root.join(&best.actor.encoder)).unwrap();
    let mut n = 0;
    for entry in std::fs::read_dir(root.join("config/plans")).unwrap() {
        let path = entry.unwrap().path();
        let plan = load_plan(&path).unwrap();
        for pc in &plan.configs {
            for &track in &plan.tracks {
                run_config(&best, &plan, pc, track, plan.seeds[0])
                    .unwrap_or_else(|e| panic!("{}: {}: {e:#}", path.display(), pc.name));
            }
        }
        n += 1;
    }
    assert!(n >= 5, "{n} plans");
}

#[test]
fn the_general_setting_is_the_studys_general_row() {
    // config/general.toml repeats the keys of the general plan's `prev-huber-lowlight-aug` (a
    // configuration file has no base): they may differ only in the run and the seeds.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let general = Config::load(&root.join("config/general.toml")).unwrap();
    assert_eq!(
        general.sim.tracks,
        TrackKind::training().collect::<Vec<_>>()
    );
    assert!(!general.sim.tracks.contains(&TrackKind::HELD_OUT));
    latentdrive_perception::LatentEncoder::load(&root.join(&general.actor.encoder)).unwrap();
    let plan = load_plan(&root.join("config/plans/general.toml")).unwrap();
    let pc = plan
        .configs
        .iter()
        .find(|c| c.name == "prev-huber-lowlight-aug")
        .unwrap();
    let mut study = run_config(&Config::default(), &plan, pc, TrainOn::Mix, 1).unwrap();
    study.run = general.run.clone();
    study.sim.track = general.sim.track;
    study.actor.seed = general.actor.seed;
    study.learner.seed = general.learner.seed;
    study.replay.seed = general.replay.seed;
    assert_eq!(study, general);
}

#[test]
fn the_replay_ratio_study_changes_only_the_ratio_and_the_weights_period() {
    // Its spi-512 runs are the general study's prev-huber-lowlight-aug runs, copied: the
    // same configuration, run for run (the seeds and the run's name and folder aside).
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let general = load_plan(&root.join("config/plans/general.toml")).unwrap();
    let ratio = load_plan(&root.join("config/plans/replay-ratio.toml")).unwrap();
    let base = Config::default();
    let find = |plan: &Plan, name: &str| plan.configs.iter().find(|c| c.name == name).cloned();
    let aug = find(&general, "prev-huber-lowlight-aug").unwrap();
    for seed in [1, 2, 3] {
        let mut a = run_config(&base, &general, &aug, TrainOn::Mix, seed).unwrap();
        let b = run_config(
            &base,
            &ratio,
            &find(&ratio, "spi-512").unwrap(),
            TrainOn::Mix,
            seed,
        )
        .unwrap();
        a.run = b.run.clone();
        assert_eq!(a, b);
        // The copied run was trained with exactly that configuration.
        let saved = Config::load(&root.join(&b.run.dir).join("config.toml")).unwrap();
        assert_eq!(saved, b, "seed {seed}");
    }
    for (name, spi, period) in [
        ("spi-128", 128.0, 64),
        ("spi-32", 32.0, 16),
        ("spi-8", 8.0, 4),
    ] {
        let mut c =
            run_config(&base, &ratio, &find(&ratio, name).unwrap(), TrainOn::Mix, 1).unwrap();
        let b = run_config(
            &base,
            &ratio,
            &find(&ratio, "spi-512").unwrap(),
            TrainOn::Mix,
            1,
        )
        .unwrap();
        assert_eq!(
            (c.replay.samples_per_insert, c.learner.weights_period),
            (spi, period)
        );
        // 256 environment steps between broadcasts in every row.
        assert_eq!(c.learner.weights_period as f64 * 512.0 / spi, 256.0);
        (c.replay.samples_per_insert, c.learner.weights_period) = (512.0, 256);
        c.run = b.run.clone();
        assert_eq!(c, b, "{name}");
    }
}

#[test]
fn curves_count_only_finished_runs() {
    let dir = std::env::temp_dir().join(format!("ld-curves-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let plan = Plan {
        dir: dir.display().to_string(),
        seeds: vec![1, 2],
        tracks: vec![TrainOn::Track(TrackKind::RightTurn)],
        eval_tracks: vec![],
        eval_weathers: default_weathers(),
        eval_episodes: 5,
        max_steps: 1000,
        configs: vec![PlanConfig {
            name: "paper".into(),
            ..PlanConfig::default()
        }],
    };
    let pc = &plan.configs[0];
    let mut csv = String::from(
        "t_ms,actor,env,episode,track,weather,seed,return,length,crashed,success,own_lane_fraction,mean_abs_dsteer,epsilon,policy_version,env_steps\n",
    );
    for i in 0..10u64 {
        csv.push_str(&format!(
            "{},0,0,{i},right-turn,clear,7,1.0,100,false,true,0.9,0.1,0.05,1,{}\n",
            1000 + i,
            100 * (i + 1)
        ));
    }
    for seed in [1, 2] {
        let run = run_dir(&plan, pc, TrainOn::Track(TrackKind::RightTurn), seed);
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(run.join("episodes.csv"), &csv).unwrap();
    }
    // Seed 1 finished, seed 2 is still training.
    let result = trained("paper", "right-turn", vec![]);
    std::fs::write(
        run_dir(&plan, pc, TrainOn::Track(TrackKind::RightTurn), 1).join("result.json"),
        serde_json::to_vec(&result).unwrap(),
    )
    .unwrap();
    let curves = finished_curves(&plan, pc, TrainOn::Track(TrackKind::RightTurn)).unwrap();
    assert_eq!(curves.len(), 1);
    assert_eq!(curves[0].len(), 10);
    assert_eq!(curves[0][9], (1000.0, 1.0));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn plans_with_clashing_or_empty_names_are_refused() {
    let plan = |names: &[&str]| Plan {
        dir: "x".into(),
        seeds: vec![1],
        tracks: vec![TrainOn::Track(TrackKind::RightTurn)],
        eval_tracks: vec![],
        eval_weathers: default_weathers(),
        eval_episodes: 5,
        max_steps: 100,
        configs: names
            .iter()
            .map(|n| PlanConfig {
                name: n.to_string(),
                ..PlanConfig::default()
            })
            .collect(),
    };
    assert!(check_plan(&plan(&["paper", "barrier-aware reward"])).is_ok());
    assert!(check_plan(&plan(&["more actions", "more-actions"])).is_err());
    assert!(check_plan(&plan(&["(!)"])).is_err());
    assert!(check_plan(&plan(&[])).is_err());
}

/// A seed-1 run of 1 000 steps, trained, with these evaluations.
fn trained(config: &str, track: &str, evals: Vec<EvalReport>) -> RunResult {
    RunResult {
        config: config.into(),
        track: track.into(),
        seed: 1,
        env_steps: 1000,
        max_steps: Some(1000),
        seconds: 1.0,
        steps_to_90: None,
        seconds_to_90: None,
        steps_to_95: None,
        seconds_to_95: None,
        evals,
        checkpoint: String::new(),
    }
}

#[test]
fn only_selects_a_configuration_or_one_of_its_seeds() {
    let f = |s: &str| s.parse::<RunFilter>();
    let pc = PlanConfig {
        name: "Best wide".into(),
        ..Default::default()
    };
    let all = f("best-wide").unwrap();
    assert_eq!(all.seed, None);
    assert!(all.selects(&pc, 1) && all.selects(&pc, 3));
    assert!(f("Best wide").unwrap().selects(&pc, 2), "by name too");
    let two = f("best-wide/2").unwrap();
    assert_eq!(
        (two.to_string().as_str(), two.seed),
        ("best-wide/2", Some(2))
    );
    assert!(two.selects(&pc, 2) && !two.selects(&pc, 3));
    assert!(!f("best").unwrap().selects(&pc, 2));
    assert!(f("best/two").unwrap_err().contains("not a seed"));
    assert!(f("/2").is_err() && f("").is_err());
}

#[test]
fn a_trained_run_lacks_exactly_the_cells_the_plan_gained() {
    let plan: Plan = toml::from_str(
        r#"
dir = "x"
seeds = [1]
tracks = ["mix"]
eval_weathers = ["clear", "sunset"]
max_steps = 1000
[[config]]
name = "paper"
[config.overrides.sim]
tracks = ["straight", "hairpin"]
"#,
    )
    .unwrap();
    let cfg = run_config(&Config::default(), &plan, &plan.configs[0], TrainOn::Mix, 1).unwrap();
    let cell = |t: &str, w: &str| EvalReport {
        track: t.into(),
        weather: w.into(),
        episodes: plan.eval_episodes,
        ..Default::default()
    };
    let mut result = trained(
        "paper",
        "mix",
        vec![cell("straight", "clear"), cell("town", "sunset")],
    );
    use {TrackKind as T, Weather as W};
    // The mix's families and the held-out one, weather by weather, in the plan's order.
    assert_eq!(
        missing_cells(&plan, &plan.configs[0], TrainOn::Mix, &cfg, &result),
        [
            (T::Hairpin, W::Clear),
            (T::Town, W::Clear),
            (T::Straight, W::Sunset),
            (T::Hairpin, W::Sunset),
        ]
    );
    result.evals = ["straight", "hairpin", "town"]
        .iter()
        .flat_map(|t| [cell(t, "clear"), cell(t, "sunset")])
        .collect();
    let pc = &plan.configs[0];
    assert!(missing_cells(&plan, pc, TrainOn::Mix, &cfg, &result).is_empty());
    // A configuration that asks for more episodes lacks every cell evaluated with fewer.
    let more = PlanConfig {
        eval_episodes: Some(plan.eval_episodes + 1),
        ..pc.clone()
    };
    assert_eq!(
        missing_cells(&plan, &more, TrainOn::Mix, &cfg, &result).len(),
        6
    );
    result.evals[1].episodes = plan.eval_episodes + 1;
    assert_eq!(
        missing_cells(&plan, &more, TrainOn::Mix, &cfg, &result).len(),
        5
    );
}

#[test]
fn runs_go_seed_by_seed_and_honour_each_configs_seeds_steps_and_base() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let plan: Plan = toml::from_str(&format!(
        r#"
dir = "x"
seeds = [1, 2]
tracks = ["right-turn", "left-turn"]
max_steps = 1000
[[config]]
name = "paper"
max_steps = 3000
[[config]]
name = "best"
base = "{}"
seeds = [2, 7]
[config.overrides.learner]
gamma = 0.5
"#,
        root.join("config/best.toml").display()
    ))
    .unwrap();
    check_plan(&plan).unwrap();
    let order: Vec<(String, &str, u64)> = plan
        .runs()
        .iter()
        .map(|(pc, t, s)| (pc.name.clone(), t.name(), *s))
        .collect();
    let want = [
        ("paper", "right-turn", 1),
        ("paper", "left-turn", 1),
        ("paper", "right-turn", 2),
        ("paper", "left-turn", 2),
        ("best", "right-turn", 2),
        ("best", "left-turn", 2),
        ("best", "right-turn", 7),
        ("best", "left-turn", 7),
    ];
    assert_eq!(
        order,
        want.iter()
            .map(|(c, t, s)| (c.to_string(), *t, *s))
            .collect::<Vec<_>>()
    );
    let paper_base = Config::default();
    let paper = run_config(
        &paper_base,
        &plan,
        &plan.configs[0],
        TrainOn::Track(TrackKind::RightTurn),
        1,
    )
    .unwrap();
    assert_eq!(paper.run.max_steps, 3000);
    assert_eq!(paper.sim.actions, paper_base.sim.actions);
    let best = run_config(
        &paper_base,
        &plan,
        &plan.configs[1],
        TrainOn::Track(TrackKind::LeftTurn),
        7,
    )
    .unwrap();
    assert_eq!(best.run.max_steps, 1000);
    assert_eq!(best.sim.actions.len(), 5, "from config/best.toml");
    assert_eq!(
        best.learner.gamma, 0.5,
        "overrides apply on top of the base file"
    );
    assert_eq!(best.sim.track, TrackKind::LeftTurn);
    let bad: Plan = toml::from_str(
        "dir = \"x\"\nseeds = [1]\ntracks = [\"right-turn\"]\nmax_steps = 10\n[[config]]\nname = \"a\"\nseeds = []\n",
    )
    .unwrap();
    assert!(check_plan(&bad).is_err());
}

#[test]
fn a_mix_trains_on_its_configurations_tracks_and_is_named_mix() {
    let plan: Plan = toml::from_str(
        r#"
dir = "x"
seeds = [1]
tracks = ["mix", "curvy"]
max_steps = 1000
[[config]]
name = "general"
[config.overrides.sim]
tracks = ["s-bend", "hairpin", "random"]
[[config]]
name = "one"
"#,
    )
    .unwrap();
    check_plan(&plan).unwrap();
    let base = Config::default();
    let mix = run_config(&base, &plan, &plan.configs[0], TrainOn::Mix, 1).unwrap();
    assert_eq!(
        mix.sim.tracks,
        [TrackKind::SBend, TrackKind::Hairpin, TrackKind::Random]
    );
    assert!(
        mix.run.dir.ends_with("general/mix/seed-1"),
        "{}",
        mix.run.dir
    );
    let curvy = TrainOn::Track(TrackKind::Curvy);
    let one = run_config(&base, &plan, &plan.configs[0], curvy, 1).unwrap();
    assert!(
        one.sim.tracks.is_empty(),
        "a named track trains on that track alone"
    );
    assert_eq!(one.sim.track, TrackKind::Curvy);
    let err = run_config(&base, &plan, &plan.configs[1], TrainOn::Mix, 1).unwrap_err();
    assert!(
        format!("{err:#}").contains("sim.tracks is empty"),
        "{err:#}"
    );
    let unknown = toml::from_str::<Plan>(
        "dir = \"x\"\nseeds = [1]\ntracks = [\"moon\"]\nmax_steps = 10\n[[config]]\nname = \"a\"\n",
    );
    assert!(format!("{}", unknown.unwrap_err()).contains("or mix"));
}
