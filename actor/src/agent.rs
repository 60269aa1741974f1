//! The actor's decision loop without the network, the renderer or the encoder: ε-greedy
//! choices, transitions (with n-step returns and the novelty bonus) and episode bookkeeping;
//! what is published is batched by [`crate::outbox`]. The same episode tally and success rule
//! serve greedy evaluation ([`crate::eval`]).
//!
//! [`crate::service`] feeds it what the environments and the encoder produce and sends what it
//! returns; everything here is deterministic given its seeds.

use crate::novelty::Novelty;
use crate::nstep::NStep;
use latentdrive_common::Rng;
use latentdrive_common::config::{Config, SimConfig, TRAINING_SEEDS_START};
use latentdrive_common::messages::{EpisodeRecord, EpisodeSummary, JSON_VERSION};
use latentdrive_common::transition::{LATENT_DIM, Latent, Transition};
use latentdrive_policy::QPolicy;
use latentdrive_sim::outcome::Reversals;
use latentdrive_sim::{Scenario, StepInfo};
use std::collections::VecDeque;

/// Whether a finished episode counts as a success: it ran to the step limit without crashing
/// or leaving the road.
pub fn is_success(info: &StepInfo, cfg: &SimConfig) -> bool {
    info.truncated && !info.terminated && info.step >= cfg.max_episode_steps
}

/// One episode's running totals, for training summaries and evaluation reports alike.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeTally {
    pub ret: f64,
    pub sum_l: f64,
    pub sum_r: f64,
    /// Steps wholly in the own lane (`l = 0` and `r = 0`).
    pub in_lane: u32,
    pub sum_dsteer: f64,
    pub last_steer: f32,
    pub steps: u32,
    /// Steering reversals over the last steps (what tells a swinging failure).
    pub reversals: Reversals,
}

impl EpisodeTally {
    /// Counts one step.
    pub fn add(&mut self, info: &StepInfo) {
        self.ret += info.reward as f64;
        self.sum_l += info.l as f64;
        self.sum_r += info.r as f64;
        if info.l == 0.0 && info.r == 0.0 {
            self.in_lane += 1;
        }
        if self.steps > 0 {
            self.sum_dsteer += (info.steer - self.last_steer).abs() as f64;
        }
        self.last_steer = info.steer;
        self.reversals.add(self.steps, info.steer);
        self.steps += 1;
    }

    /// Fraction of steps wholly in the own lane.
    pub fn own_lane_fraction(&self) -> f64 {
        self.in_lane as f64 / self.steps.max(1) as f64
    }

    /// Mean |Δsteer| between consecutive steps.
    pub fn mean_abs_dsteer(&self) -> f64 {
        self.sum_dsteer / (self.steps.max(2) - 1) as f64
    }

    pub fn mean_l(&self) -> f64 {
        self.sum_l / self.steps.max(1) as f64
    }

    pub fn mean_r(&self) -> f64 {
        self.sum_r / self.steps.max(1) as f64
    }
}

/// ε-greedy: for each env, the greedy action with probability 1 − ε, else a uniform one; with
/// no greedy actions yet (no weights), every action is uniform. One random number decides
/// exploration and, when exploring, one more picks the action.
pub fn epsilon_greedy(
    greedy: Option<&[usize]>,
    epsilon: f64,
    num_actions: usize,
    rng: &mut Rng,
    out: &mut [usize],
) {
    for (i, a) in out.iter_mut().enumerate() {
        *a = match greedy {
            Some(g) if rng.f64() >= epsilon => g[i],
            _ => rng.below(num_actions as u64) as usize,
        };
    }
}

/// The track seed of actor `actor`'s `k`-th episode in env `env`, at or above
/// [`TRAINING_SEEDS_START`] (evaluation seeds lie below). Distinct for every actor id below
/// 2²⁰, env below 2¹¹ and episode below 2³² of one `base`: the three are packed into 63 bits
/// and mixed by a bijection of 63-bit numbers keyed by `base`.
pub fn episode_seed(base: u64, actor: u32, env: usize, k: u64) -> u64 {
    let packed =
        ((actor as u64 & 0xF_FFFF) << 43) | ((env as u64 & 0x7FF) << 32) | (k & 0xFFFF_FFFF);
    TRAINING_SEEDS_START | mix63(packed ^ (mix63(base & LOW63) ^ 0x2545_F491_4F6C_DD1D) & LOW63)
}

const LOW63: u64 = TRAINING_SEEDS_START - 1;

/// A bijection of `[0, 2⁶³)` that mixes every bit into every other (xor-shifts and odd
/// multipliers modulo 2⁶³, SplitMix64's constants).
fn mix63(mut x: u64) -> u64 {
    x ^= x >> 31;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9) & LOW63;
    x ^= x >> 29;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB) & LOW63;
    x ^ (x >> 32)
}

/// A globally distinct episode id: actor, env and the env's episode counter.
pub fn episode_id(actor: u32, env: usize, k: u64) -> u64 {
    ((actor as u64) << 48) | ((env as u64 & 0xFFFF) << 32) | (k & 0xFFFF_FFFF)
}

/// Latents of `n` images as the encoder gives them (row-major, 64 floats each).
pub fn to_latents(flat: &[f32]) -> Vec<Latent> {
    let mut out = Vec::with_capacity(flat.len() / LATENT_DIM);
    latents_into(flat, &mut out);
    out
}

/// As [`to_latents`], into `out` (cleared first).
pub fn latents_into(flat: &[f32], out: &mut Vec<Latent>) {
    out.clear();
    out.extend(flat.chunks_exact(LATENT_DIM).map(|c| {
        let mut l = [0f32; LATENT_DIM];
        l.copy_from_slice(c);
        l
    }));
}

/// An episode that just ended, and the scenario its env goes on with.
#[derive(Clone, Debug, PartialEq)]
pub struct Ended {
    pub env: usize,
    pub episode: u64,
    pub tally: EpisodeTally,
    pub success: bool,
    pub crashed: bool,
    /// The env's next episode: reset it to this, then [`Agent::restart`] it with its latent.
    pub next: Scenario,
}

impl Ended {
    /// The `episodes/<actor>` message of this episode, played on `scenario`.
    pub fn summary(&self, actor: u32, scenario: &Scenario, at: Moment) -> EpisodeSummary {
        let t = &self.tally;
        EpisodeSummary {
            v: JSON_VERSION,
            record: EpisodeRecord {
                t_ms: at.t_ms,
                actor,
                env: self.env,
                episode: self.episode,
                track: scenario.track.to_string(),
                weather: scenario.weather.to_string(),
                seed: scenario.seed,
                ret: t.ret,
                length: t.steps,
                crashed: self.crashed,
                success: self.success,
                own_lane_fraction: t.own_lane_fraction(),
                mean_abs_dsteer: t.mean_abs_dsteer(),
                epsilon: at.epsilon,
                policy_version: at.policy_version,
                env_steps: at.env_steps,
            },
            mean_l: t.mean_l(),
            mean_r: t.mean_r(),
        }
    }
}

/// Where the run stood when an episode ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Moment {
    pub epsilon: f64,
    pub policy_version: u64,
    /// Environment steps of all actors together.
    pub env_steps: u64,
    pub t_ms: u64,
}

/// Success and return of the last episodes, for the status.
const RECENT: usize = 100;

/// One actor's envs, from the agent's side: their current latents, the actions chosen, the
/// running episodes.
pub struct Agent {
    id: u32,
    seed: u64,
    sim: SimConfig,
    num_actions: usize,
    rng: Rng,
    novelty: Option<Novelty>,
    latents: Vec<Latent>,
    /// Each env's action before its current latent (`None` at an episode's first step).
    previous: Vec<Option<u8>>,
    /// The network's input rows when it sees the previous action.
    inputs: Vec<f32>,
    actions: Vec<usize>,
    greedy: Vec<usize>,
    nsteps: Vec<NStep>,
    tallies: Vec<EpisodeTally>,
    /// Episode id of each env's running episode, and its episode counter.
    episodes: Vec<(u64, u64)>,
    recent: VecDeque<(bool, f64)>,
}

impl Agent {
    /// Actor `id`'s agent for `cfg.actor.envs` envs.
    pub fn new(cfg: &Config, id: u32) -> Agent {
        let n = cfg.actor.envs;
        let novelty = (cfg.actor.novelty_bonus > 0.0).then(|| {
            Novelty::new(
                cfg.actor.novelty_bonus as f32,
                cfg.actor.novelty_bits,
                cfg.actor.seed,
            )
        });
        Agent {
            id,
            seed: cfg.actor.seed,
            sim: cfg.sim.clone(),
            num_actions: cfg.sim.actions.len(),
            rng: Rng::stream(cfg.actor.seed, 0xAC70_0000 + id as u64),
            novelty,
            latents: vec![[0.0; LATENT_DIM]; n],
            previous: vec![None; n],
            inputs: Vec::new(),
            actions: vec![0; n],
            greedy: Vec::with_capacity(n),
            nsteps: (0..n)
                .map(|_| NStep::new(cfg.actor.n_step, cfg.learner.gamma as f32))
                .collect(),
            tallies: vec![EpisodeTally::default(); n],
            episodes: (0..n).map(|i| (episode_id(id, i, 0), 0)).collect(),
            recent: VecDeque::with_capacity(RECENT + 1),
        }
    }

    /// Envs.
    pub fn len(&self) -> usize {
        self.latents.len()
    }

    pub fn is_empty(&self) -> bool {
        self.latents.is_empty()
    }

    /// The scenario of env `env`'s `k`-th episode.
    pub fn scenario(&self, env: usize, k: u64) -> Scenario {
        Scenario::from_config(&self.sim, episode_seed(self.seed, self.id, env, k))
    }

    /// The scenarios the envs start with.
    pub fn first_scenarios(&self) -> Vec<Scenario> {
        (0..self.len()).map(|i| self.scenario(i, 0)).collect()
    }

    /// Sets every env's current latent (at the start).
    pub fn start(&mut self, latents: Vec<Latent>) {
        assert_eq!(latents.len(), self.len(), "one latent per env");
        self.latents = latents;
    }

    /// The current latents, row-major.
    pub fn latents(&self) -> &[Latent] {
        &self.latents
    }

    /// Chooses every env's action ε-greedily with `policy` (uniform without one), which sees
    /// each env's previous action too if its network takes it.
    pub fn act(&mut self, policy: Option<&QPolicy>, epsilon: f64) -> &[usize] {
        let greedy = policy.map(|p| {
            let latents = self.latents.as_flattened();
            p.greedy_after_into(latents, &self.previous, &mut self.inputs, &mut self.greedy);
            self.greedy.as_slice()
        });
        epsilon_greedy(
            greedy,
            epsilon,
            self.num_actions,
            &mut self.rng,
            &mut self.actions,
        );
        &self.actions
    }

    /// Takes the step's results (one [`StepInfo`] and the next latent per env, the actions of
    /// [`Agent::act`] chosen by weights `version`): returns the transitions now complete and the
    /// episodes that ended. Ended envs must be reset and [`Agent::restart`]ed.
    pub fn observe(
        &mut self,
        infos: &[StepInfo],
        next: Vec<Latent>,
        version: u64,
    ) -> (Vec<Transition>, Vec<Ended>) {
        let (mut transitions, mut ended) = (Vec::new(), Vec::new());
        let mut next = next;
        self.observe_into(infos, &mut next, version, &mut transitions, &mut ended);
        (transitions, ended)
    }

    /// As [`Agent::observe`], without allocating: the new latents are taken from `next` (which
    /// gets the old ones back, as a buffer), the transitions and ended episodes appended to
    /// `transitions` and `ended`.
    pub fn observe_into(
        &mut self,
        infos: &[StepInfo],
        next: &mut Vec<Latent>,
        version: u64,
        transitions: &mut Vec<Transition>,
        ended: &mut Vec<Ended>,
    ) {
        assert!(
            infos.len() == self.len() && next.len() == self.len(),
            "one step result per env"
        );
        for (i, info) in infos.iter().enumerate() {
            self.tallies[i].add(info);
            let bonus = self.novelty.as_mut().map_or(0.0, |n| n.visit(&next[i]));
            let t = Transition {
                state: self.latents[i],
                action: self.actions[i] as u8,
                prev_action: self.previous[i],
                reward: info.reward + bonus,
                next_state: next[i],
                done: info.terminated,
                bootstrap_steps: 1,
                actor: self.id,
                episode: self.episodes[i].0,
                step: info.step - 1,
                policy_version: version,
            };
            self.nsteps[i].push_into(t, info.done(), transitions);
            self.previous[i] = (!info.done()).then_some(self.actions[i] as u8);
            if info.done() {
                ended.push(self.end_episode(i, info));
            }
        }
        std::mem::swap(&mut self.latents, next);
    }

    fn end_episode(&mut self, i: usize, info: &StepInfo) -> Ended {
        let tally = std::mem::take(&mut self.tallies[i]);
        let success = is_success(info, &self.sim);
        self.recent.push_back((success, tally.ret));
        if self.recent.len() > RECENT {
            self.recent.pop_front();
        }
        let (episode, k) = self.episodes[i];
        self.episodes[i] = (episode_id(self.id, i, k + 1), k + 1);
        Ended {
            env: i,
            episode,
            tally,
            success,
            crashed: info.crashed,
            next: self.scenario(i, k + 1),
        }
    }

    /// Env `env`'s new episode begins at `latent`.
    pub fn restart(&mut self, env: usize, latent: Latent) {
        self.latents[env] = latent;
        self.previous[env] = None;
    }

    /// Success rate over the last 100 episodes (0 before the first).
    pub fn recent_success_rate(&self) -> f64 {
        self.recent.iter().filter(|r| r.0).count() as f64 / self.recent.len().max(1) as f64
    }

    /// Mean return over the last 100 episodes.
    pub fn recent_return(&self) -> f64 {
        self.recent.iter().map(|r| r.1).sum::<f64>() / self.recent.len().max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::config::TrackKind;
    use latentdrive_sim::physics::Pose;

    fn info(step: u32, reward: f32, done: Option<&str>) -> StepInfo {
        StepInfo {
            reward,
            step,
            l: if reward < 1.0 { 0.5 } else { 0.0 },
            r: 0.0,
            steer: 0.4 * (step % 2) as f32,
            terminated: done == Some("crash"),
            crashed: done == Some("crash"),
            truncated: done == Some("limit"),
            distance: 0.0,
            lateral_offset: 0.0,
            speed: 6.0,
            barrier_gap: f32::INFINITY,
            pose: Pose {
                x: 0.0,
                y: 0.0,
                yaw: 0.0,
            },
        }
    }

    fn latent(x: f32) -> Latent {
        [x; LATENT_DIM]
    }

    fn cfg(envs: usize) -> Config {
        let mut c = Config::default();
        c.actor.envs = envs;
        c.sim.max_episode_steps = 3;
        c
    }

    #[test]
    fn the_tally_counts_lane_and_steering_as_evaluation_reports_them() {
        let mut t = EpisodeTally::default();
        for (k, r) in [1.0, 1.0, 0.5, 1.0].into_iter().enumerate() {
            t.add(&info(k as u32 + 1, r, None));
        }
        // Steering 0.4, 0, 0.4, 0 (steps 1..4): three changes of 0.4.
        assert_eq!(t.steps, 4);
        assert_eq!(t.own_lane_fraction(), 0.75);
        assert!((t.mean_abs_dsteer() - 0.4).abs() < 1e-6);
        assert_eq!(t.ret, 3.5);
        assert_eq!(EpisodeTally::default().mean_abs_dsteer(), 0.0);
    }

    #[test]
    fn epsilon_greedy_explores_at_rate_epsilon() {
        let mut rng = Rng::new(4);
        let greedy = vec![2usize; 10_000];
        let mut out = vec![0; 10_000];
        epsilon_greedy(Some(&greedy), 0.3, 3, &mut rng, &mut out);
        // Exploring picks the greedy action a third of the time: 1 − 0.3·2/3 = 0.8 greedy.
        let share = out.iter().filter(|&&a| a == 2).count() as f64 / 1e4;
        assert!((share - 0.8).abs() < 0.02, "{share}");
        epsilon_greedy(Some(&greedy), 0.0, 3, &mut rng, &mut out);
        assert!(out.iter().all(|&a| a == 2));
        epsilon_greedy(None, 0.0, 3, &mut rng, &mut out);
        assert!((0..3).all(|a| out.contains(&a)));
    }

    #[test]
    fn episode_seeds_are_distinct_and_above_evaluation_seeds() {
        use latentdrive_common::config::EVAL_SEEDS_END;
        const { assert!(EVAL_SEEDS_END < TRAINING_SEEDS_START) };
        let mut seen = std::collections::HashSet::new();
        for actor in [0, 1, 2, 3, 1000, (1 << 20) - 1] {
            for env in [0, 1, 2, 7, 2047] {
                for k in (0..200).chain([4095, 4096, 1 << 31, u32::MAX as u64]) {
                    let s = episode_seed(3, actor, env, k);
                    assert!(s >= TRAINING_SEEDS_START, "{s}");
                    seen.insert(s);
                }
            }
        }
        assert_eq!(seen.len(), 6 * 5 * 204, "every seed distinct");
        assert_eq!(episode_seed(3, 1, 2, 7), episode_seed(3, 1, 2, 7));
        // Another base, other tracks.
        let other: std::collections::HashSet<u64> =
            (0..200).map(|k| episode_seed(4, 0, 0, k)).collect();
        assert!(other.iter().all(|s| !seen.contains(s)));
    }

    #[test]
    fn the_seed_mixer_is_a_bijection_of_63_bits() {
        // Invertible steps only: distinct inputs stay distinct, outputs stay below 2⁶³.
        let xs: Vec<u64> = (0..10_000u64).chain([LOW63, LOW63 - 1, 1 << 62]).collect();
        let ys: std::collections::HashSet<u64> = xs.iter().map(|&x| mix63(x)).collect();
        assert_eq!(ys.len(), xs.len());
        assert!(ys.iter().all(|&y| y <= LOW63));
    }

    #[test]
    fn transitions_and_episode_ends_follow_the_steps() {
        let c = cfg(2);
        let mut agent = Agent::new(&c, 7);
        assert_eq!(agent.first_scenarios()[1].track, TrackKind::RightTurn);
        agent.start(vec![latent(0.0), latent(10.0)]);
        let a = agent.act(None, 1.0).to_vec();
        // Env 0 goes on; env 1 crashes.
        let (t, ended) = agent.observe(
            &[info(1, 1.0, None), info(1, -5.0, Some("crash"))],
            vec![latent(1.0), latent(11.0)],
            4,
        );
        assert_eq!(t.len(), 2);
        assert_eq!(
            (t[0].state[0], t[0].next_state[0], t[0].action),
            (0.0, 1.0, a[0] as u8)
        );
        assert!(t[1].done && t[1].reward == -5.0 && t[1].policy_version == 4);
        assert_eq!((t[0].actor, t[0].step), (7, 0));
        assert_eq!(ended.len(), 1);
        let e = &ended[0];
        assert_eq!(
            (e.env, e.episode, e.success, e.crashed),
            (1, episode_id(7, 1, 0), false, true)
        );
        assert_eq!(e.next, agent.scenario(1, 1));
        agent.restart(1, latent(20.0));
        assert_eq!(agent.latents()[1][0], 20.0);
        assert_eq!((t[0].prev_action, t[1].prev_action), (None, None));
        // Env 0 runs to the step limit: a success.
        let b = agent.act(None, 1.0).to_vec();
        let (t, _) = agent.observe(
            &[info(2, 1.0, None), info(1, 1.0, None)],
            vec![latent(2.0), latent(21.0)],
            4,
        );
        // Each transition names the action before its state; a new episode starts with none.
        assert_eq!(t[0].prev_action, Some(a[0] as u8));
        assert_eq!((t[0].action, t[1].prev_action), (b[0] as u8, None));
        agent.act(None, 1.0);
        let (_, ended) = agent.observe(
            &[info(3, 1.0, Some("limit")), info(2, 1.0, None)],
            vec![latent(3.0), latent(22.0)],
            5,
        );
        assert!(ended[0].success && ended[0].tally.steps == 3);
        assert_eq!(agent.recent_success_rate(), 0.5);
        let summary = ended[0].summary(
            7,
            &agent.scenario(0, 0),
            Moment {
                epsilon: 0.5,
                policy_version: 5,
                env_steps: 99,
                t_ms: 1,
            },
        );
        let r = &summary.record;
        assert_eq!((r.length, r.success, r.env_steps), (3, true, 99));
        assert_eq!(r.episode, episode_id(7, 0, 0));
    }

    /// A network that sees the previous action gets each env's own: one whose only weights
    /// read the previous action's one-hot repeats that action, every env its own.
    #[test]
    fn a_network_that_sees_the_previous_action_gets_each_envs_own() {
        use latentdrive_policy::qnet::NetShape;
        use safetensors::{Dtype, tensor::TensorView};
        let shape = NetShape::new(&[], 3).unwrap().with_previous_action(true);
        // The one layer, `[67, 3]`: zero but for an identity from the one-hot inputs.
        let mut weight = vec![0f32; (LATENT_DIM + 3) * 3];
        for k in 0..3 {
            weight[(LATENT_DIM + k) * 3 + k] = 1.0;
        }
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let (w, b) = (bytes(&weight), bytes(&[0.0; 3]));
        let views = [
            (
                "layers.0.weight",
                TensorView::new(Dtype::F32, vec![LATENT_DIM + 3, 3], &w).unwrap(),
            ),
            (
                "layers.0.bias",
                TensorView::new(Dtype::F32, vec![3], &b).unwrap(),
            ),
        ];
        let file = safetensors::serialize(views, None).unwrap();
        let policy = QPolicy::from_bytes(&file, &shape).unwrap();
        let mut agent = Agent::new(&cfg(16), 1);
        agent.start(vec![latent(0.0); 16]);
        let first = agent.act(None, 1.0).to_vec();
        assert!(first.iter().any(|&a| a != first[0]), "{first:?}");
        agent.observe(&[info(1, 1.0, None); 16], vec![latent(0.0); 16], 1);
        assert_eq!(agent.act(Some(&policy), 0.0), first.as_slice());
        // After an episode's end, no previous action: all zeros, ties go to action 0.
        agent.observe(&[info(2, 1.0, Some("crash")); 16], vec![latent(0.0); 16], 1);
        assert_eq!(agent.act(Some(&policy), 0.0), &[0; 16]);
    }
}
