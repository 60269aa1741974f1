#!/usr/bin/env python3
"""Stable-Baselines3's DQN on LatentDrive's right turn: the peer that `latentdrive train` is
measured against (BENCHMARKS.md, "Against Stable-Baselines3").

The task and the paper's hyperparameters, as config/default.toml holds them: the latent
observation of the shipped default encoder (64 floats), the three steering values
(-0.4, 0, 0.4), the network 64-100-50-25-15-8-3 with ReLU, a buffer of 7 500, batch 512,
gamma 0.999, Adam at 1e-4 (eps 1e-5, burn's), gradient norm clipped at 10, the target network
copied every 256 updates, epsilon 0.9 -> 0.05 over 100 000 steps, learning from 1 000
transitions on, one gradient step per environment step. Stock SB3 differs in one thing it
hard-codes: its loss is the Huber loss (`--loss mse` patches in the paper's squared error).

Training episodes run on track seeds below 1 000 000; after training the greedy policy drives
`--eval-episodes` episodes on the unseen seeds 1 000 000, 1 000 001, ... (as `latentdrive
eval`). Prints one JSON object (and writes it to `--out`): environment steps/s, updates/s,
steps and minutes to 90 % training success (the mean of the last 100 episodes, as
`latentdrive experiment` counts it), and the greedy success rate.

    pip install "./python[bench]"      # the package, Stable-Baselines3, PyTorch
    OMP_WAIT_POLICY=PASSIVE python3 bench/sb3_dqn.py --seed 1 --max-steps 150000 --out sb3.json

`bench/peers.sh` runs it and `latentdrive experiment` on the same seeds one after the other.
"""

import argparse
import json
import os
import sys
import time
from collections import deque

import gymnasium as gym
import numpy as np

import latentdrive  # noqa: F401  (registers the environments)
from latentdrive.policy import EVAL_SEED

TRAIN_SEEDS = EVAL_SEED  # training track seeds stay below the evaluation ones


class TrainingSeeds(gym.Wrapper):
    """Resets draw their track seed from [0, 1 000 000) with the wrapper's own generator, and
    every finished episode's success (500 steps without a crash or leaving the road) is kept."""

    def __init__(self, env, seed):
        super().__init__(env)
        self.rng = np.random.default_rng(seed)
        self.successes = deque(maxlen=100)
        self.episodes = 0

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=int(self.rng.integers(0, TRAIN_SEEDS)), options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            self.episodes += 1
            self.successes.append(bool(truncated and not terminated))
        return obs, reward, terminated, truncated, info


def make_callback(env, target, report_every):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        """Notes when training success first reaches `target`, and prints progress."""

        def __init__(self):
            super().__init__()
            self.start = time.monotonic()
            self.reached = None
            self.seen = 0

        def _on_step(self):
            if env.episodes != self.seen:
                self.seen = env.episodes
                rate = np.mean(env.successes) if len(env.successes) == 100 else 0.0
                if self.reached is None and rate >= target:
                    self.reached = (self.num_timesteps, time.monotonic() - self.start)
            if self.num_timesteps % report_every == 0:
                elapsed = time.monotonic() - self.start
                recent = np.mean(env.successes) if env.successes else 0.0
                print(
                    f"sb3: {self.num_timesteps} steps, {elapsed:.0f} s, "
                    f"{self.num_timesteps / elapsed:.0f} steps/s, {env.episodes} episodes, "
                    f"success (last {len(env.successes)}) {recent:.0%}",
                    file=sys.stderr,
                    flush=True,
                )
            return True

    return Progress()


def greedy_success(model, episodes, weather):
    env = gym.make("LatentDrive/RightTurn-v0", observation="latent", weather=weather)
    successes = 0
    for k in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + k)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, _ = env.step(int(action))
            done = terminated or truncated
        successes += bool(truncated and not terminated)
    return successes / episodes


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=1, help="SB3's seed and the training seeds' (default 1)")
    p.add_argument("--max-steps", type=int, default=150_000, help="environment steps (default 150 000, run.max_steps)")
    p.add_argument("--eval-episodes", type=int, default=100, help="greedy episodes on unseen seeds (default 100)")
    p.add_argument("--loss", choices=["huber", "mse"], default="huber", help="SB3's Huber loss (stock) or the paper's squared error")
    p.add_argument("--threads", type=int, default=1, help="PyTorch threads (default 1: the simulator renders on the other core)")
    p.add_argument("--out", help="also write the JSON here")
    args = p.parse_args()
    if args.max_steps < 1000 or args.eval_episodes < 1:
        p.error("--max-steps must be at least 1 000 and --eval-episodes at least 1")

    import torch
    from stable_baselines3 import DQN

    torch.set_num_threads(args.threads)
    if args.loss == "mse":
        import stable_baselines3.dqn.dqn as sb3_dqn

        # The paper's loss, mean(0.5 td^2), where SB3 hard-codes smooth_l1_loss.
        sb3_dqn.F.smooth_l1_loss = lambda q, y: 0.5 * torch.nn.functional.mse_loss(q, y)

    env = TrainingSeeds(gym.make("LatentDrive/RightTurn-v0", observation="latent"), args.seed)
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=1e-4,
        buffer_size=7500,
        learning_starts=1000,
        batch_size=512,
        gamma=0.999,
        train_freq=1,
        gradient_steps=1,
        # SB3 counts this in environment steps; with one update per step it is 256 updates.
        target_update_interval=256,
        exploration_initial_eps=0.9,
        exploration_final_eps=0.05,
        exploration_fraction=min(1.0, 100_000 / args.max_steps),
        max_grad_norm=10.0,
        policy_kwargs=dict(
            net_arch=[100, 50, 25, 15, 8],
            activation_fn=torch.nn.ReLU,
            optimizer_kwargs=dict(eps=1e-5),
        ),
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    callback = make_callback(env, 0.9, 5000)
    start = time.monotonic()
    model.learn(total_timesteps=args.max_steps, callback=callback)
    seconds = time.monotonic() - start
    eval_start = time.monotonic()
    success = greedy_success(model, args.eval_episodes, "clear")
    report = {
        "framework": "stable-baselines3",
        "sb3": __import__("stable_baselines3").__version__,
        "torch": torch.__version__,
        "threads": args.threads,
        "loss": args.loss,
        "seed": args.seed,
        "env_steps": int(model.num_timesteps),
        "updates": int(model._n_updates),
        "train_seconds": round(seconds, 1),
        "env_steps_per_s": round(model.num_timesteps / seconds, 1),
        "updates_per_s": round(model._n_updates / seconds, 1),
        "episodes": env.episodes,
        "steps_to_90": callback.reached[0] if callback.reached else None,
        "seconds_to_90": round(callback.reached[1], 1) if callback.reached else None,
        "eval_episodes": args.eval_episodes,
        "eval_seconds": round(time.monotonic() - eval_start, 1),
        "success_rate": success,
    }
    print(json.dumps(report))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    main()
