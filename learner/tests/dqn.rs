//! The DQN: convergence to Q* on a known MDP, the target network's schedule, Double DQN and
//! Huber targets and losses, checkpoints.

use latentdrive_common::Rng;
use latentdrive_common::config::{Config, LearnerConfig};
use latentdrive_common::transition::{SampledTransition, Transition};
use latentdrive_learner::dqn::{
    DIVERGENCE_MARGIN, Divergence, DivergenceWatch, Dqn, DqnConfig, DqnError, ONLINE_FILE,
    OPTIMIZER_FILE, STATE_FILE, q_value_bound, random_batch,
};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};

/// The default configuration's DQN with `learner` as its `[learner]` section.
fn learner(learner: LearnerConfig) -> DqnConfig {
    DqnConfig {
        learner,
        ..DqnConfig::default()
    }
}

/// A fresh, empty folder under the system's temporary one.
fn temp_dir(name: &str) -> PathBuf {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let dir = std::env::temp_dir().join(format!(
        "latentdrive-learner-{}-{}-{name}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn item(t: Transition, weight: f32) -> SampledTransition {
    SampledTransition {
        key: 0,
        probability: 1.0,
        weight,
        transition: t,
    }
}

fn random_latents(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n * 64).map(|_| rng.range(-1.0, 1.0) as f32).collect()
}

// (a) A deterministic chain 0-1-2-3-[4]: actions left, stay, right; stepping into state 4 ends
// the episode with reward 1, every other step gives 0. With γ = 0.9, V*(s) = γ^(3−s) and
// Q*(s, a) = 1 if a leads to 4, else γ·V*(s') for the state s' it leads to.
const GOAL: usize = 4;
const GAMMA: f64 = 0.9;

fn chain_step(s: usize, a: usize) -> usize {
    match a {
        0 => s.saturating_sub(1),
        1 => s,
        _ => s + 1,
    }
}

fn chain_q_star(s: usize, a: usize) -> f64 {
    let next = chain_step(s, a);
    if next == GOAL {
        1.0
    } else {
        GAMMA * GAMMA.powi(3 - next as i32)
    }
}

fn one_hot(s: usize) -> [f32; 64] {
    let mut x = [0.0; 64];
    x[s] = 1.0;
    x
}

// (b) One state, three actions, a cost for changing the action: r = 1 − ½·|a − previous| (no
// cost at the first step), never ending. With γ = ½ keeping the action is best, V* = 2 and
// Q*(previous p, a) = 1 − ½·|a − p| + γ·V*(a) = 2 − ½·|a − p| (all 2 at the first step).
// The latent alone cannot tell these apart; with the previous action in the input it can.
const SWITCH_GAMMA: f64 = 0.5;

fn switching_batch() -> Vec<SampledTransition> {
    let mut batch = Vec::new();
    for previous in [None, Some(0u8), Some(1), Some(2)] {
        for a in 0..3u8 {
            let mut t = Transition::zeroed();
            t.state = one_hot(0);
            t.next_state = one_hot(0);
            t.prev_action = previous;
            t.action = a;
            t.reward = 1.0 - 0.5 * previous.map_or(0.0, |p| (a as f32 - p as f32).abs());
            batch.push(item(t, 1.0));
        }
    }
    batch
}

fn switching_q_star(previous: Option<u8>, a: u8) -> f64 {
    2.0 - 0.5 * previous.map_or(0.0, |p| (a as f64 - p as f64).abs())
}

/// The largest |Q − Q*| on the switching MDP after `updates` updates, and the greedy action
/// after each previous action.
fn train_switching(previous_action: bool, updates: usize) -> (f64, Vec<usize>) {
    let cfg = DqnConfig {
        num_actions: 3,
        ..learner(LearnerConfig {
            gamma: SWITCH_GAMMA,
            learning_rate: 1e-3,
            target_update_period: 100,
            previous_action,
            seed: 7,
            ..LearnerConfig::default()
        })
    };
    let mut dqn = Dqn::new(cfg).unwrap();
    let batch = switching_batch();
    for _ in 0..updates {
        dqn.update(&batch).unwrap();
    }
    let previous = [None, Some(0u8), Some(1), Some(2)];
    let mut rows = Vec::new();
    for p in previous {
        dqn.shape().push_input(&mut rows, &one_hot(0), p);
    }
    let q = dqn.q_values(&rows, previous.len());
    let mut worst = 0.0f64;
    for (i, p) in previous.into_iter().enumerate() {
        for a in 0..3u8 {
            worst = worst.max((q[i * 3 + a as usize] as f64 - switching_q_star(p, a)).abs());
        }
    }
    (worst, dqn.policy().greedy(&rows, previous.len()))
}

#[test]
fn with_the_previous_action_in_its_input_it_learns_what_changing_the_action_costs() {
    let (worst, greedy) = train_switching(true, 4000);
    // The smallest gap between Q* values is 0.5.
    assert!(worst < 0.1, "max |Q − Q*| = {worst:.4}");
    // Keep the action (at the first step any action is best; ties go to the lowest).
    assert_eq!(greedy[1..], [0, 1, 2]);
    // Without it the same DQN cannot: one Q-value per action for all four previous actions
    // (its fixed point Q(a) = E[r | a] + γ·max Q: 1.5 for a = 1, 1.375 for the others).
    let (worst, greedy) = train_switching(false, 4000);
    assert!(worst > 0.3, "max |Q − Q*| = {worst:.4}");
    assert!(greedy.iter().all(|&a| a == greedy[0]), "{greedy:?}");
}

#[test]
fn converges_to_q_star_on_a_chain_mdp() {
    let cfg = DqnConfig {
        num_actions: 3,
        ..learner(LearnerConfig {
            gamma: GAMMA,
            learning_rate: 1e-3,
            target_update_period: 100,
            seed: 7,
            ..LearnerConfig::default()
        })
    };
    let mut dqn = Dqn::new(cfg).unwrap();
    let mut batch = Vec::new();
    for s in 0..GOAL {
        for a in 0..3 {
            let next = chain_step(s, a);
            let mut t = Transition::zeroed();
            t.state = one_hot(s);
            t.next_state = one_hot(next);
            t.action = a as u8;
            t.done = next == GOAL;
            t.reward = if t.done { 1.0 } else { 0.0 };
            batch.push(item(t, 1.0));
        }
    }
    for _ in 0..4000 {
        dqn.update(&batch).unwrap();
    }
    let latents: Vec<f32> = (0..GOAL).flat_map(one_hot).collect();
    let q = dqn.q_values(&latents, GOAL);
    let mut worst = 0.0f64;
    for s in 0..GOAL {
        for a in 0..3 {
            worst = worst.max((q[s * 3 + a] as f64 - chain_q_star(s, a)).abs());
        }
    }
    // Tolerance 0.05 on every Q(s, a) (the smallest gap between Q* values is 0.073); over seeds
    // 0–11 the largest error measured was 0.021.
    assert!(worst < 0.05, "max |Q − Q*| = {worst:.4}, Q = {q:?}");
    // And the greedy policy heads right everywhere.
    assert_eq!(dqn.policy().greedy(&latents, GOAL), vec![2; GOAL]);
    // A converged network stays under the return bound (rewards ≤ 1, γ 0.9: 10).
    let mut watch = DivergenceWatch::new(q_value_bound(GAMMA, 1.0));
    let top = q.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    assert_eq!(watch.observe(top), None, "max Q {top}");
}

#[test]
fn the_q_bound_is_the_largest_discounted_return_and_the_watch_reports_each_crossing_once() {
    assert!((q_value_bound(0.999, 1.0) - 1000.0).abs() < 1e-6);
    assert!((q_value_bound(0.99, 1.5) - 150.0).abs() < 1e-9);
    assert_eq!(q_value_bound(1.0, 1.0), f64::INFINITY);
    // The bound is the sum of γ^k for rewards of 1 at every step.
    let sum: f64 = (0..200_000).map(|k| 0.999f64.powi(k)).sum();
    assert!((sum - q_value_bound(0.999, 1.0)).abs() < 1e-3, "{sum}");

    // Within the margin is overestimation near the bound, not divergence.
    let mut near = DivergenceWatch::new(100.0);
    assert!((near.limit() - 110.0).abs() < 1e-9, "{}", near.limit());
    assert_eq!(near.observe(100.7), None);
    assert_eq!(near.observe(100.0 * (1.0 + DIVERGENCE_MARGIN)), None);
    assert_eq!(near.observe(111.0), Some(Divergence::Crossed));
    assert!(near.above());

    let mut w = DivergenceWatch::new(1000.0);
    assert_eq!(w.bound(), 1000.0);
    let seen: Vec<_> = [
        500.0,
        999.0,
        1000.0,
        1200.0,
        9400.0,
        800.0,
        700.0,
        f64::NAN,
        f64::NAN,
    ]
    .into_iter()
    .map(|q| (w.observe(q), w.above()))
    .collect();
    assert_eq!(
        seen,
        vec![
            (None, false),
            (None, false),
            (None, false),
            (Some(Divergence::Crossed), true),
            (None, true),
            (Some(Divergence::Recovered), false),
            (None, false),
            (Some(Divergence::Crossed), true),
            (None, true),
        ]
    );
}

// (b)
#[test]
fn target_network_changes_exactly_every_256_updates() {
    let mut dqn = Dqn::new(learner(LearnerConfig {
        seed: 3,
        ..LearnerConfig::default()
    }))
    .unwrap();
    assert_eq!(dqn.config().learner.target_update_period, 256);
    let batch = random_batch(32, 3, 11);
    let probe = random_latents(8, 12);
    let mut before = dqn.target_q_values(&probe, 8);
    assert_eq!(bits(&before), bits(&dqn.q_values(&probe, 8)));
    let mut refreshes = Vec::new();
    for u in 1..=800u64 {
        dqn.update(&batch).unwrap();
        assert_eq!(dqn.updates(), u);
        let after = dqn.target_q_values(&probe, 8);
        if bits(&after) != bits(&before) {
            refreshes.push(u);
            // A refresh copies the online network exactly.
            assert_eq!(bits(&after), bits(&dqn.q_values(&probe, 8)));
        }
        before = after;
    }
    assert_eq!(refreshes, vec![256, 512, 768]);
}

/// Transitions from random latents: not terminal, `bootstrap_steps` 1.
fn bootstrapping_batch(n: usize, seed: u64) -> Vec<SampledTransition> {
    random_batch(n, 3, seed)
        .into_iter()
        .map(|mut s| {
            s.transition.done = false;
            s.transition.bootstrap_steps = 1;
            s
        })
        .collect()
}

// (c)
#[test]
fn double_dqn_values_the_online_networks_action_with_the_target_network() {
    let dir = temp_dir("double");
    let gamma = 0.9;
    let cfg = learner(LearnerConfig {
        gamma,
        learning_rate: 1e-2,
        target_update_period: 1_000_000,
        double_dqn: true,
        seed: 21,
        ..LearnerConfig::default()
    });
    let mut double = Dqn::new(cfg.clone()).unwrap();
    // Move the online network away from the target one.
    let train = random_batch(64, 3, 5);
    for _ in 0..40 {
        double.update(&train).unwrap();
    }
    double.save(&dir).unwrap();
    let vanilla = Dqn::load(
        &dir,
        DqnConfig {
            learner: LearnerConfig {
                double_dqn: false,
                ..cfg.learner.clone()
            },
            ..cfg
        },
    )
    .unwrap();

    let n = 256;
    let batch = bootstrapping_batch(n, 6);
    let next: Vec<f32> = batch.iter().flat_map(|s| s.transition.next_state).collect();
    let online_q = double.q_values(&next, n);
    let target_q = double.target_q_values(&next, n);
    assert_eq!(bits(&target_q), bits(&vanilla.target_q_values(&next, n)));
    let y_double = double.td_targets(&batch).unwrap();
    let y_vanilla = vanilla.td_targets(&batch).unwrap();
    let mut differ = 0;
    for i in 0..n {
        let r = batch[i].transition.reward as f64;
        let tq = &target_q[i * 3..(i + 1) * 3];
        let oq = &online_q[i * 3..(i + 1) * 3];
        let max = tq.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
        let greedy = (0..3).fold(0, |b, a| if oq[a] > oq[b] { a } else { b });
        let expect_vanilla = r + gamma * max;
        let expect_double = r + gamma * tq[greedy] as f64;
        assert!((y_vanilla[i] as f64 - expect_vanilla).abs() < 1e-5);
        assert!((y_double[i] as f64 - expect_double).abs() < 1e-5);
        assert!(y_double[i] <= y_vanilla[i] + 1e-6);
        if (tq[greedy] as f64) < max - 1e-4 {
            differ += 1;
            assert!(y_double[i] < y_vanilla[i]);
        }
    }
    // The case is built so that the two networks disagree on some greedy actions.
    assert!(differ > 0, "online and target agree everywhere");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn targets_discount_by_gamma_to_the_bootstrap_steps_and_stop_at_terminals() {
    let gamma = 0.95;
    let dqn = Dqn::new(learner(LearnerConfig {
        gamma,
        seed: 2,
        ..LearnerConfig::default()
    }))
    .unwrap();
    let mut batch = bootstrapping_batch(3, 8);
    batch[1].transition.bootstrap_steps = 3;
    batch[2].transition.done = true;
    let next: Vec<f32> = batch.iter().flat_map(|s| s.transition.next_state).collect();
    let tq = dqn.target_q_values(&next, 3);
    let max = |i: usize| {
        tq[i * 3..i * 3 + 3]
            .iter()
            .cloned()
            .fold(f32::MIN, f32::max) as f64
    };
    let r = |i: usize| batch[i].transition.reward as f64;
    let y = dqn.td_targets(&batch).unwrap();
    assert!((y[0] as f64 - (r(0) + gamma * max(0))).abs() < 1e-5);
    assert!((y[1] as f64 - (r(1) + gamma.powi(3) * max(1))).abs() < 1e-5);
    assert_eq!(y[2], batch[2].transition.reward);
}

/// Three terminal transitions whose TD errors are exactly 0.5, −2 and 3 for `dqn`, with
/// importance weights 1, 0.5 and 0.25.
fn hand_batch(dqn: &Dqn) -> Vec<SampledTransition> {
    let latents = random_latents(3, 30);
    let q = dqn.q_values(&latents, 3);
    let (actions, tds, weights) = ([0u8, 2, 1], [0.5f32, -2.0, 3.0], [1.0f32, 0.5, 0.25]);
    (0..3)
        .map(|i| {
            let mut t = Transition::zeroed();
            t.state.copy_from_slice(&latents[i * 64..(i + 1) * 64]);
            t.action = actions[i];
            t.done = true;
            t.reward = q[i * 3 + actions[i] as usize] + tds[i];
            item(t, weights[i])
        })
        .collect()
}

#[test]
fn huber_and_squared_losses_match_their_formulas_on_a_hand_case() {
    let dir = temp_dir("huber");
    let cfg = learner(LearnerConfig {
        huber: true,
        huber_delta: 1.0,
        seed: 4,
        ..LearnerConfig::default()
    });
    let mut huber = Dqn::new(cfg.clone()).unwrap();
    huber.save(&dir).unwrap();
    let mut squared = Dqn::load(
        &dir,
        DqnConfig {
            learner: LearnerConfig {
                huber: false,
                ..cfg.learner.clone()
            },
            ..cfg.clone()
        },
    )
    .unwrap();
    let mut wide = Dqn::load(
        &dir,
        DqnConfig {
            learner: LearnerConfig {
                huber_delta: 2.5,
                ..cfg.learner.clone()
            },
            ..cfg
        },
    )
    .unwrap();
    let batch = hand_batch(&huber);
    let q: Vec<f32> = batch
        .iter()
        .zip([0.5, -2.0, 3.0])
        .map(|(s, td)| s.transition.reward - td)
        .collect();

    // Huber, δ = 1: ½·0.5² = 0.125, 1·(2 − ½) = 1.5, 1·(3 − ½) = 2.5; weighted mean
    // (0.125 + 0.75 + 0.625) / 3 = 0.5.
    let h = huber.update(&batch).unwrap();
    assert!((h.loss - 0.5).abs() < 1e-5, "huber loss {}", h.loss);
    // δ = 2.5: ½·0.25 = 0.125, ½·4 = 2, 2.5·(3 − 1.25) = 4.375 → (0.125 + 1 + 1.09375) / 3.
    let w = wide.update(&batch).unwrap();
    assert!(
        (w.loss - 2.21875 / 3.0).abs() < 1e-5,
        "huber(2.5) loss {}",
        w.loss
    );
    // ½·td²: 0.125, 2, 4.5 → (0.125 + 1 + 1.125) / 3 = 0.75.
    let s = squared.update(&batch).unwrap();
    assert!((s.loss - 0.75).abs() < 1e-5, "squared loss {}", s.loss);

    for stats in [&h, &w, &s] {
        for (got, want) in stats.td_errors.iter().zip([0.5, 2.0, 3.0]) {
            assert!((got - want).abs() < 1e-5, "{:?}", stats.td_errors);
        }
        let mean = q.iter().sum::<f32>() / 3.0;
        let max = q.iter().cloned().fold(f32::MIN, f32::max);
        assert!((stats.mean_q - mean).abs() < 1e-5 && (stats.max_q - max).abs() < 1e-5);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_update_lowers_the_loss_on_its_batch() {
    let mut dqn = Dqn::new(learner(LearnerConfig {
        seed: 8,
        ..LearnerConfig::default()
    }))
    .unwrap();
    let batch = random_batch(128, 3, 2);
    let first = dqn.update(&batch).unwrap().loss;
    let mut last = first;
    for _ in 0..50 {
        last = dqn.update(&batch).unwrap().loss;
    }
    assert!(last < first, "{first} → {last}");
}

#[test]
fn invalid_batches_and_configurations_are_errors() {
    let mut dqn = Dqn::new(DqnConfig::default()).unwrap();
    assert!(matches!(dqn.update(&[]), Err(DqnError::Batch(_))));
    let mut batch = random_batch(4, 3, 1);
    batch[2].transition.action = 3;
    assert!(matches!(dqn.update(&batch), Err(DqnError::Batch(_))));
    let mut batch = random_batch(4, 3, 1);
    batch[1].transition.next_state[5] = f32::NAN;
    assert!(matches!(dqn.update(&batch), Err(DqnError::Batch(_))));
    let mut batch = random_batch(4, 3, 1);
    batch[0].weight = f32::INFINITY;
    assert!(matches!(dqn.update(&batch), Err(DqnError::Batch(_))));
    assert_eq!(dqn.updates(), 0);
    assert!(matches!(
        Dqn::new(DqnConfig {
            num_actions: 0,
            ..DqnConfig::default()
        }),
        Err(DqnError::Actions(0))
    ));
    for bad in [
        learner(LearnerConfig {
            gamma: 1.5,
            ..LearnerConfig::default()
        }),
        learner(LearnerConfig {
            target_update_period: 0,
            ..LearnerConfig::default()
        }),
        learner(LearnerConfig {
            learning_rate: 0.0,
            ..LearnerConfig::default()
        }),
    ] {
        assert!(matches!(Dqn::new(bad), Err(DqnError::Config(_))));
    }
}

#[test]
fn the_dqn_has_the_configurations_numbers_and_no_others() {
    // One set of numbers: the DQN's defaults are config/default.toml's (the paper's setting
    // with this implementation's learning rate 1e-4 and clipping at 10: 1e-3 diverged).
    let cfg = DqnConfig::default();
    assert_eq!(cfg, DqnConfig::from_config(&Config::default()));
    let l = &cfg.learner;
    assert_eq!(
        (cfg.num_actions, l.gamma, l.learning_rate, l.max_grad_norm),
        (3, 0.999, 1e-4, 10.0)
    );
    assert_eq!(
        (l.target_update_period, l.seed, l.batch_size),
        (256, 5, 512)
    );
    assert!(!l.double_dqn && !l.huber && l.huber_delta == 1.0);
    let mut five = Config::default();
    five.sim.actions = vec![-0.4, -0.2, 0.0, 0.2, 0.4];
    five.learner.huber_delta = 2.0;
    let c = DqnConfig::from_config(&five);
    assert_eq!((c.num_actions, c.learner.huber_delta), (5, 2.0));
    let json = serde_json::to_string(&cfg).unwrap();
    assert_eq!(serde_json::from_str::<DqnConfig>(&json).unwrap(), cfg);
    assert!(serde_json::from_str::<DqnConfig>(r#"{"num_actions": 7, "gama": 0.9}"#).is_err());
}

#[test]
fn a_checkpoint_of_the_first_state_format_still_loads() {
    let dir = temp_dir("format-1");
    let cfg = DqnConfig::default();
    let mut dqn = Dqn::new(cfg.clone()).unwrap();
    dqn.update(&random_batch(16, 3, 1)).unwrap();
    dqn.save(&dir).unwrap();
    // What the learner wrote before its hyperparameters became the configuration's.
    let old = r#"{"format": "latentdrive-dqn/1", "updates": 1, "config": {"num_actions": 3,
        "gamma": 0.999, "learning_rate": 0.001, "target_update_period": 256,
        "double_dqn": false, "huber": false, "huber_delta": 1.0, "seed": 0, "max_grad_norm": 0.0}}"#;
    std::fs::write(dir.join(STATE_FILE), old).unwrap();
    let back = Dqn::load(&dir, cfg.clone()).unwrap();
    assert_eq!(back.updates(), 1);
    assert!(back.online_bytes() == dqn.online_bytes());
    assert!(
        Dqn::load(
            &dir,
            DqnConfig {
                num_actions: 5,
                ..cfg
            }
        )
        .is_err()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

// (e)
#[test]
fn checkpoint_resumes_bit_identically() {
    let dir = temp_dir("checkpoint");
    let cfg = learner(LearnerConfig {
        target_update_period: 4,
        seed: 17,
        ..LearnerConfig::default()
    });
    let mut a = Dqn::new(cfg.clone()).unwrap();
    for i in 0..10 {
        a.update(&random_batch(64, 3, 100 + i)).unwrap();
    }
    a.save(&dir).unwrap();
    for file in [
        "online.safetensors",
        "target.safetensors",
        "optimizer.bin",
        "dqn_state.json",
    ] {
        assert!(dir.join(file).is_file(), "{file}");
    }
    let mut b = Dqn::load(&dir, cfg.clone()).unwrap();
    assert_eq!(b.updates(), 10);
    assert!(b.online_bytes() == a.online_bytes());
    assert!(b.target_bytes() == a.target_bytes());

    let next = random_batch(64, 3, 999);
    let (sa, sb) = (a.update(&next).unwrap(), b.update(&next).unwrap());
    assert_eq!(sa.loss.to_bits(), sb.loss.to_bits());
    assert_eq!(bits(&sa.td_errors), bits(&sb.td_errors));
    let after_one = b.online_bytes();
    assert!(
        a.online_bytes() == after_one,
        "weights differ after one update"
    );
    // Two more, 12 and 13: the target refresh at update 12 happens on both.
    for i in 0..2 {
        a.update(&random_batch(64, 3, 500 + i)).unwrap();
        b.update(&random_batch(64, 3, 500 + i)).unwrap();
    }
    assert_eq!(a.updates(), 13);
    assert!(a.target_bytes() == b.target_bytes());
    assert!(a.online_bytes() == b.online_bytes());

    // The comparison does see the optimizer: with fresh Adam moments the same update gives
    // other weights.
    let fresh = temp_dir("fresh");
    Dqn::new(cfg.clone()).unwrap().save(&fresh).unwrap();
    std::fs::copy(fresh.join(OPTIMIZER_FILE), dir.join(OPTIMIZER_FILE)).unwrap();
    std::fs::remove_dir_all(&fresh).unwrap();
    let mut c = Dqn::load(&dir, cfg).unwrap();
    c.update(&next).unwrap();
    assert!(c.online_bytes() != after_one);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn loading_a_broken_checkpoint_names_the_file() {
    let dir = temp_dir("broken");
    let cfg = DqnConfig::default();
    let err = Dqn::load(&dir, cfg.clone()).err().expect("no checkpoint");
    assert!(err.to_string().contains(STATE_FILE), "{err}");

    Dqn::new(cfg.clone()).unwrap().save(&dir).unwrap();
    assert!(Dqn::load(&dir, cfg.clone()).is_ok());
    let err = Dqn::load(
        &dir,
        DqnConfig {
            num_actions: 5,
            ..cfg.clone()
        },
    )
    .err()
    .expect("5 actions");
    assert!(err.to_string().contains(STATE_FILE), "{err}");

    let online = std::fs::read(dir.join(ONLINE_FILE)).unwrap();
    std::fs::write(dir.join(ONLINE_FILE), &online[..online.len() / 2]).unwrap();
    let err = Dqn::load(&dir, cfg.clone())
        .err()
        .expect("truncated weights");
    assert!(err.to_string().contains(ONLINE_FILE), "{err}");
    std::fs::write(dir.join(ONLINE_FILE), &online).unwrap();

    std::fs::write(dir.join(OPTIMIZER_FILE), b"not an optimizer state").unwrap();
    let err = Dqn::load(&dir, cfg.clone())
        .err()
        .expect("bad optimizer state");
    assert!(err.to_string().contains(OPTIMIZER_FILE), "{err}");

    std::fs::write(dir.join(STATE_FILE), b"{").unwrap();
    let err = Dqn::load(&dir, cfg).err().expect("bad state");
    assert!(err.to_string().contains(STATE_FILE), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn dqn_and_policy_can_move_to_other_threads() {
    fn send<T: Send>() {}
    fn sync<T: Sync>() {}
    send::<Dqn>();
    send::<latentdrive_policy::QPolicy>();
    sync::<latentdrive_policy::QPolicy>();
}

#[test]
fn a_network_of_other_widths_trains_resumes_and_is_refused_by_other_widths() {
    let dir = temp_dir("widths");
    let cfg = learner(LearnerConfig {
        hidden: vec![32, 16],
        ..LearnerConfig::default()
    });
    let mut a = Dqn::new(cfg.clone()).unwrap();
    let before = a.online_bytes();
    for i in 0..3 {
        a.update(&random_batch(64, 3, 40 + i)).unwrap();
    }
    assert!(a.online_bytes() != before);
    a.save(&dir).unwrap();
    let b = Dqn::load(&dir, cfg).unwrap();
    assert!(b.online_bytes() == a.online_bytes());
    // The paper's widths do not fit these weights: an error naming the weights file.
    let err = Dqn::load(&dir, DqnConfig::default())
        .err()
        .expect("the paper's widths");
    assert!(err.to_string().contains(ONLINE_FILE), "{err}");
    for hidden in [vec![0], vec![8; 9]] {
        let bad = learner(LearnerConfig {
            hidden,
            ..LearnerConfig::default()
        });
        assert!(Dqn::new(bad).is_err());
    }
    let _ = std::fs::remove_dir_all(&dir);
}
