//! n-step returns, per environment: `R = Σ_{k<n} γ^k r_{t+k}`, bootstrapping from the state
//! `n` steps later (fewer at the end of an episode).

use latentdrive_common::transition::{Latent, Transition};
use std::collections::VecDeque;

/// One environment's recent steps.
pub struct NStep {
    n: usize,
    gamma: f32,
    window: VecDeque<Transition>,
}

impl NStep {
    pub fn new(n: usize, gamma: f32) -> Self {
        NStep {
            n: n.max(1),
            gamma,
            window: VecDeque::with_capacity(n.max(1) + 1),
        }
    }

    /// Adds a one-step transition; returns the n-step transitions now complete. At the end
    /// of an episode (`end_of_episode`: terminated or truncated) every pending one is flushed.
    pub fn push(&mut self, t: Transition, end_of_episode: bool) -> Vec<Transition> {
        let mut out = Vec::new();
        self.push_into(t, end_of_episode, &mut out);
        out
    }

    /// As [`NStep::push`], appending to `out` (no allocation once the window and `out` have
    /// their capacity).
    pub fn push_into(&mut self, t: Transition, end_of_episode: bool, out: &mut Vec<Transition>) {
        let next: Latent = t.next_state;
        let done = t.done;
        self.window.push_back(t);
        if self.window.len() == self.n {
            out.push(self.combine(next, done));
            self.window.pop_front();
        }
        if end_of_episode {
            while !self.window.is_empty() {
                out.push(self.combine(next, done));
                self.window.pop_front();
            }
        }
    }

    /// The transition from the window's first state to `next`.
    fn combine(&self, next: Latent, done: bool) -> Transition {
        let mut first = self.window[0].clone();
        let mut reward = 0.0f32;
        let mut discount = 1.0f32;
        for t in &self.window {
            reward += discount * t.reward;
            discount *= self.gamma;
        }
        first.reward = reward;
        first.next_state = next;
        first.done = done;
        first.bootstrap_steps = self.window.len() as u8;
        first
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(step: u32, reward: f32, done: bool) -> Transition {
        let mut x = Transition::zeroed();
        x.step = step;
        x.reward = reward;
        x.done = done;
        x.state[0] = step as f32;
        x.next_state[0] = step as f32 + 1.0;
        x
    }

    #[test]
    fn one_step_is_the_identity() {
        let mut n = NStep::new(1, 0.9);
        let out = n.push(t(0, 2.0, false), false);
        assert_eq!(out, vec![t(0, 2.0, false)]);
    }

    #[test]
    fn three_step_returns_and_episode_end() {
        let mut n = NStep::new(3, 0.5);
        assert!(n.push(t(0, 1.0, false), false).is_empty());
        assert!(n.push(t(1, 2.0, false), false).is_empty());
        let out = n.push(t(2, 4.0, false), false);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].reward, 1.0 + 0.5 * 2.0 + 0.25 * 4.0);
        assert_eq!(out[0].state[0], 0.0);
        assert_eq!(out[0].next_state[0], 3.0);
        assert_eq!(out[0].bootstrap_steps, 3);
        // A crash: the two pending ones flush, terminal, with shorter horizons.
        let out = n.push(t(3, -5.0, true), true);
        assert_eq!(out.len(), 3);
        assert_eq!(out[0].reward, 2.0 + 0.5 * 4.0 + 0.25 * -5.0);
        assert_eq!(out[1].reward, 4.0 + 0.5 * -5.0);
        assert_eq!(out[2].reward, -5.0);
        assert!(out.iter().all(|x| x.done && x.next_state[0] == 4.0));
        assert_eq!(
            out.iter().map(|x| x.bootstrap_steps).collect::<Vec<_>>(),
            vec![3, 2, 1]
        );
        assert!(
            n.push(t(0, 1.0, false), false).is_empty(),
            "a new episode starts empty"
        );
    }
}
