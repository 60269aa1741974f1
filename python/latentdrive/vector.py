"""N LatentDrive environments stepped together by the Rust ``VecEnv`` (one render submission
and, for latents, one encoder batch for all of them), as a Gymnasium ``VectorEnv``."""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from . import _latentdrive
from .env import (
    OBSERVATIONS,
    _image,
    _runtime_dir,
    default_encoder,
    make_config,
    observation_space,
)


class LatentDriveVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` copies of :class:`latentdrive.env.LatentDriveEnv` (the same options).

    ``reset(seed=s)`` gives environment ``i`` the track of seed ``s + i`` (a list gives each
    its own); an environment whose episode ends is reset in the same step
    (``AutoresetMode.SAME_STEP``) to a seed drawn from the vector env's generator: the
    observation returned is the new episode's first, and the last one of the ended episode
    is in ``info["final_obs"]`` (its info in ``info["final_info"]``).

    Each environment's episode is the single environment's, bit for bit; latents are encoded
    for all environments in one batch, which changes their last bits (under 1e-4) against
    encoding them one by one.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 8,
        track: str = "right-turn",
        weather: str = "clear",
        observation: str = "latent",
        steering=None,
        reward=None,
        sim=None,
        config=None,
        encoder=None,
    ):
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, not {observation!r}")
        _runtime_dir()
        self.observation_kind = observation
        self._sim = _latentdrive.Sim(
            make_config(track, weather, steering, reward, sim, config),
            int(num_envs),
            (encoder or default_encoder()) if observation == "latent" else None,
        )
        self.num_envs = self._sim.num_envs
        self.single_observation_space = observation_space(observation)
        self.single_action_space = spaces.Discrete(len(self._sim.actions))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed=None, options=None):
        first = seed if seed is None or isinstance(seed, int) else int(list(seed)[0])
        super().reset(seed=first)
        if seed is None:
            seeds = [self._draw_seed() for _ in range(self.num_envs)]
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = [int(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} environments")
        for i, s in enumerate(seeds):
            if s < 0:
                raise ValueError(f"seed must not be negative, not {s}")
            self._sim.reset(i, s)
        infos = {}
        for i in range(self.num_envs):
            infos = self._add_info(infos, self._sim.info(i), i)
        return self._observations(), infos

    def step(self, actions):
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not self.action_space.contains(
            actions.astype(np.int64)
        ):
            raise ValueError(f"actions {actions!r} are not in {self.action_space}")
        self._sim.step([int(a) for a in actions])
        env_infos = [self._sim.info(i) for i in range(self.num_envs)]
        rewards = np.array([i["reward"] for i in env_infos], dtype=np.float64)
        terminated = np.array([i["terminated"] for i in env_infos], dtype=np.bool_)
        truncated = np.array([i["truncated"] for i in env_infos], dtype=np.bool_)
        obs = self._observations()
        infos = {}
        for i, info in enumerate(env_infos):
            infos = self._add_info(infos, info, i)
        ended = np.flatnonzero(terminated | truncated)
        if len(ended):
            final_obs = np.full(self.num_envs, None, dtype=object)
            final_info = np.full(self.num_envs, None, dtype=object)
            for i in ended:
                final_obs[i] = _index(obs, i)
                final_info[i] = env_infos[i]
                self._sim.reset(int(i), self._draw_seed())
            infos["final_obs"], infos["_final_obs"] = final_obs, terminated | truncated
            infos["final_info"], infos["_final_info"] = final_info, terminated | truncated
            obs = self._observations()
        return obs, rewards, terminated, truncated, infos

    def _draw_seed(self) -> int:
        return int(self.np_random.integers(0, 2**63))

    def _observations(self):
        n = self.num_envs
        if self.observation_kind == "latent":
            flat = np.frombuffer(self._sim.latents(), dtype="<f4").astype(np.float32)
            return flat.reshape(n, -1)
        rgb = np.stack([_image(self._sim.rgb(i), 3) for i in range(n)])
        if self.observation_kind == "rgb":
            return rgb
        labels = np.stack([_image(self._sim.labels(i), 1) for i in range(n)])
        return {"rgb": rgb, "labels": labels}


def _index(obs, i):
    if isinstance(obs, dict):
        return {k: v[i].copy() for k, v in obs.items()}
    return obs[i].copy()
