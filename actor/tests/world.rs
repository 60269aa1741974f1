//! The actor's environments in two lanes (the second lane rendering while the first lane's
//! frames are encoded) step, show and encode what one lane does: the same reports every step,
//! the same latents, across episode ends and restarts; with the training frames' changes
//! (`actor.augment_*`) too, which reach the encoder and not the frames the envs show.

use latentdrive_actor::agent::Agent;
use latentdrive_actor::world::World;
use latentdrive_common::config::{Config, TrackKind};
use latentdrive_common::net::Clock;
use latentdrive_common::status::ActorTimes;
use latentdrive_common::transition::Latent;
use latentdrive_perception::LatentEncoder;
use latentdrive_sim::Gpu;
use std::path::Path;

fn world(lanes: usize, cfg: &mut Config, gpu: &std::sync::Arc<Gpu>) -> (World, Agent) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    cfg.actor.lanes = lanes;
    let encoder = LatentEncoder::load(&root.join("models/encoder-default")).unwrap();
    let agent = Agent::new(cfg, 0);
    let world = World::new(cfg, &agent.first_scenarios(), encoder, gpu.clone()).unwrap();
    (world, agent)
}

#[test]
fn two_lanes_step_and_encode_as_one_lane() {
    two_lanes_as_one(Config::default());
}

#[test]
fn two_lanes_step_and_encode_as_one_lane_with_changed_frames() {
    let mut cfg = Config::default();
    (cfg.actor.augment_dark, cfg.actor.augment_streaks) = (0.5, 0.5);
    two_lanes_as_one(cfg);
}

#[test]
fn changed_frames_reach_the_encoder_and_not_the_envs() {
    let gpu = Gpu::new().unwrap();
    let mut cfg = Config::default();
    cfg.actor.envs = 4;
    let (mut plain, _) = world(1, &mut cfg.clone(), &gpu);
    let mut dark = cfg.clone();
    dark.actor.augment_dark = 1.0;
    let (mut darkened, _) = world(1, &mut dark, &gpu);
    let (mut again, _) = world(1, &mut dark, &gpu);
    let (p, d) = (plain.latents_now(), darkened.latents_now());
    assert_eq!(d, again.latents_now(), "the changes are deterministic");
    for i in 0..4 {
        assert_eq!(
            plain.rgb(i),
            darkened.rgb(i),
            "env {i}'s frame is as rendered"
        );
        let moved: f32 = p[i].iter().zip(&d[i]).map(|(a, b)| (a - b).abs()).sum();
        assert!(moved > 0.1, "env {i}'s latent moved by only {moved}");
    }
}

fn two_lanes_as_one(mut cfg: Config) {
    cfg.sim.track = TrackKind::RightTurn;
    cfg.actor.envs = 5; // lanes of 3 and 2
    let gpu = Gpu::new().unwrap();
    let (mut one, mut agent_one) = world(1, &mut cfg, &gpu);
    let (mut two, mut agent_two) = world(2, &mut cfg, &gpu);
    assert_eq!(two.len(), 5);
    agent_one.start(one.latents_now());
    agent_two.start(two.latents_now());
    assert_eq!(agent_one.latents(), agent_two.latents());
    let (mut next_one, mut next_two): (Vec<Latent>, Vec<Latent>) = (Vec::new(), Vec::new());
    let (mut time, mut restarts) = (ActorTimes::default(), 0);
    for step in 0..120 {
        // Hard right on every env: episodes end (off the road) and restart along the way.
        let actions = vec![cfg.sim.actions.len() - 1; 5];
        let mut clock = Clock::start();
        one.step_and_encode(&actions, &mut next_one, &mut clock, &mut time)
            .unwrap();
        two.step_and_encode(&actions, &mut next_two, &mut clock, &mut time)
            .unwrap();
        assert_eq!(one.infos, two.infos, "reports at step {step}");
        assert_eq!(next_one, next_two, "latents at step {step}");
        for i in 0..5 {
            assert_eq!(one.rgb(i), two.rgb(i), "env {i}'s frame at step {step}");
        }
        let (mut t1, mut e1, mut t2, mut e2) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        agent_one.observe_into(&one.infos, &mut next_one, 1, &mut t1, &mut e1);
        agent_two.observe_into(&two.infos, &mut next_two, 1, &mut t2, &mut e2);
        assert_eq!(e1, e2);
        restarts += e1.len();
        one.restart(&e1, &mut agent_one, &mut clock, &mut time)
            .unwrap();
        two.restart(&e2, &mut agent_two, &mut clock, &mut time)
            .unwrap();
        assert_eq!(agent_one.latents(), agent_two.latents());
    }
    assert!(restarts >= 5, "only {restarts} episodes ended");
    assert!(time.overlap_ms > 0.0);
}

/// The label autoencoder's encoder (`models/encoder-ceiling`, whose manifest reads labels) is
/// shown each env's true label image in the class colours: its latents are the encoder's of
/// those images, and the same in clear weather and at night (labels do not change with the
/// weather; the camera does).
#[test]
fn an_encoder_that_reads_labels_sees_the_label_images_whatever_the_weather() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let ceiling = || LatentEncoder::load(&root.join("models/encoder-ceiling")).unwrap();
    assert!(ceiling().reads_labels());
    assert!(
        !LatentEncoder::load(&root.join("models/encoder-default"))
            .unwrap()
            .reads_labels()
    );
    let gpu = Gpu::new().unwrap();
    let mut latents = Vec::new();
    for weather in [
        latentdrive_common::config::Weather::Clear,
        latentdrive_common::config::Weather::Night,
    ] {
        let mut cfg = Config::default();
        cfg.actor.envs = 3;
        cfg.sim.weather = weather;
        let agent = Agent::new(&cfg, 0);
        let mut w = World::new(&cfg, &agent.first_scenarios(), ceiling(), gpu.clone()).unwrap();
        let now = w.latents_now();
        let encoder = ceiling();
        for (i, latent) in now.iter().enumerate() {
            let labels = latentdrive_common::classes::colorize(w.labels(i));
            // One image alone against a lane's batch: the same up to the matrix products'
            // rounding.
            let alone = encoder.encode(&labels, 1);
            let off = latent.iter().zip(&alone).map(|(a, b)| (a - b).abs());
            assert!(off.fold(0f32, f32::max) < 1e-4, "env {i}");
        }
        latents.push((now, w.rgb(0).to_vec()));
    }
    assert_eq!(
        latents[0].0, latents[1].0,
        "the same latents in clear and at night"
    );
    assert_ne!(latents[0].1, latents[1].1, "though the cameras differ");
}
