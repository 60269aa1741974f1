"""LatentDrive's policies in PyTorch: a policy folder (a shipped ``models/policy-*``, an
experiment's kept policy, a learner checkpoint or a run folder) loaded as a
``torch.nn.Sequential``, with the encoder, action set and reward it was trained with, and
greedy evaluation in the Gymnasium environment as ``latentdrive eval`` runs it.

>>> from latentdrive.policy import load_policy
>>> policy = load_policy("models/policy-best-right-turn")
>>> env = policy.make_env(weather="sunset")
>>> obs, info = env.reset(seed=1_000_000)
>>> obs, reward, terminated, truncated, info = env.step(policy.act(obs))

PyTorch is needed only here (``pip install torch``); the environments work without it.
"""

from __future__ import annotations

import json
import os
import re
import struct
import tomllib
from dataclasses import dataclass

import numpy as np

from . import _latentdrive
from .env import LATENT as LATENT_WIDTH
from .env import LatentDriveEnv

WEIGHTS_FILE = "online.safetensors"
CONFIG_FILE = "config.toml"
STATE_FILE = "learner_state.json"
CHECKPOINTS = os.path.join("learner", "checkpoints")
# `latentdrive eval`'s first evaluation seed (`eval.seed` in config/default.toml), from the
# Rust side, where it is defined.
EVAL_SEED = _latentdrive.EVAL_SEED
_ARCHITECTURE = re.compile(r"^mlp ((?:\d+-)+\d+) relu$")


def policy_folder(path: str) -> str:
    """The policy folder ``path`` names: itself when it holds the weights, else a run folder's
    newest complete checkpoint (``learner/checkpoints/<updates>/`` with its state file). A
    relative path that is not here is looked for in the repository (``models/policy-*``)."""
    if not os.path.isabs(path) and not os.path.exists(path):
        in_repository = os.path.join(_latentdrive.REPOSITORY, path)
        if os.path.exists(in_repository):
            path = in_repository
    if os.path.isfile(os.path.join(path, WEIGHTS_FILE)):
        return path
    checkpoints = os.path.join(path, CHECKPOINTS)
    done = []
    if os.path.isdir(checkpoints):
        for name in os.listdir(checkpoints):
            if name.isdigit() and os.path.isfile(os.path.join(checkpoints, name, STATE_FILE)):
                done.append(int(name))
    if not done:
        raise FileNotFoundError(
            f"{path}: neither a policy folder (no {WEIGHTS_FILE}) nor a run folder with a "
            f"checkpoint under {CHECKPOINTS}"
        )
    return os.path.join(checkpoints, str(max(done)))


def read_safetensors(path: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The float32 tensors and the metadata of a safetensors file (checked, never trusted)."""
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 8:
        raise ValueError(f"{path}: not a safetensors file ({len(data)} bytes)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise ValueError(f"{path}: header of {n} bytes in a file of {len(data)}")
    try:
        header = json.loads(data[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: bad safetensors header: {e}") from None
    body = memoryview(data)[8 + n :]
    metadata = header.pop("__metadata__", {}) or {}
    tensors = {}
    for name, t in header.items():
        if t.get("dtype") != "F32":
            raise ValueError(f"{path}: tensor {name} is {t.get('dtype')}, not F32")
        start, end = t["data_offsets"]
        shape = tuple(t["shape"])
        if not 0 <= start <= end <= len(body) or end - start != 4 * int(np.prod(shape)):
            raise ValueError(f"{path}: tensor {name} has bad offsets {start}..{end}")
        tensors[name] = np.frombuffer(body[start:end], dtype="<f4").reshape(shape)
    return tensors, metadata


def layer_widths(tensors: dict[str, np.ndarray], metadata: dict[str, str], path: str) -> list[int]:
    """The widths ``[64, ..., actions]`` of the MLP in a weights file, checked against its
    tensors (``layers.<i>.weight`` is ``[in, out]``, burn's layout)."""
    m = _ARCHITECTURE.match(metadata.get("architecture", ""))
    if not m:
        raise ValueError(f"{path}: unknown architecture {metadata.get('architecture')!r}")
    widths = [int(w) for w in m.group(1).split("-")]
    expected = set()
    for i, (d_in, d_out) in enumerate(zip(widths, widths[1:])):
        for name, shape in ((f"layers.{i}.weight", (d_in, d_out)), (f"layers.{i}.bias", (d_out,))):
            expected.add(name)
            if name not in tensors or tensors[name].shape != shape:
                got = tensors[name].shape if name in tensors else "missing"
                raise ValueError(f"{path}: {name} should be {shape}, is {got}")
    if set(tensors) != expected:
        raise ValueError(f"{path}: unexpected tensors {sorted(set(tensors) - expected)}")
    return widths


def q_network(path: str, device: str = "cpu"):
    """The Q-network of a weights file (or of a policy folder) as a ``torch.nn.Sequential``
    of ``Linear`` and ``ReLU`` layers: latents ``[batch, 64]`` to Q-values
    ``[batch, actions]``."""
    try:
        import torch
    except ImportError:
        raise ImportError("loading a policy needs PyTorch: pip install torch") from None
    if os.path.isdir(path):
        path = os.path.join(policy_folder(path), WEIGHTS_FILE)
    tensors, metadata = read_safetensors(path)
    widths = layer_widths(tensors, metadata, path)
    layers = []
    for i, (d_in, d_out) in enumerate(zip(widths, widths[1:])):
        linear = torch.nn.Linear(d_in, d_out)
        with torch.no_grad():
            # burn stores [in, out]; torch's Linear holds [out, in].
            linear.weight.copy_(torch.from_numpy(tensors[f"layers.{i}.weight"].T.copy()))
            linear.bias.copy_(torch.from_numpy(tensors[f"layers.{i}.bias"].copy()))
        layers.append(linear)
        if i < len(widths) - 2:
            layers.append(torch.nn.ReLU())
    return torch.nn.Sequential(*layers).to(device).eval()


@dataclass
class Policy:
    """A loaded policy: its network, and what it was trained with."""

    folder: str
    network: object  # torch.nn.Sequential
    config: dict
    encoder: str

    @property
    def actions(self) -> list[float]:
        """The steering values of its action set."""
        return list(self.config["sim"]["actions"])

    @property
    def sees_previous_action(self) -> bool:
        """Whether its network also takes the previous action (``learner.previous_action``):
        the latent, then the previous action one-hot."""
        return self.network[0].in_features == LATENT_WIDTH + len(self.actions)

    def act(self, obs, previous=None) -> int | np.ndarray:
        """The greedy action of a latent (``[64]``: an int) or of a batch (``[n, 64]``).
        A network that sees the previous action gets ``previous`` (an action index, or one per
        row; ``None`` at an episode's first step) one-hot after each latent; other networks
        ignore it."""
        import torch

        obs = np.asarray(obs, dtype=np.float32)
        if self.sees_previous_action:
            rows = np.atleast_2d(obs)
            before = np.zeros((rows.shape[0], len(self.actions)), dtype=np.float32)
            if previous is not None:
                before[np.arange(rows.shape[0]), np.atleast_1d(previous)] = 1.0
            rows = np.concatenate([rows, before], axis=1)
            obs = rows[0] if obs.ndim == 1 else rows
        x = torch.as_tensor(obs)
        with torch.no_grad():
            q = self.network(x.unsqueeze(0) if x.ndim == 1 else x)
        a = q.argmax(dim=1).numpy()
        return int(a[0]) if x.ndim == 1 else a

    def make_env(self, track: str | None = None, weather: str = "clear", **kwargs) -> LatentDriveEnv:
        """The environment it drives: its ``[sim]`` configuration (actions, reward, step limit)
        and encoder, on ``track`` (default: the one it was trained on) in ``weather`` alone
        (not the training's mix of track families and weathers), as ``latentdrive eval`` sets
        it."""
        sim = {k: v for k, v in self.config["sim"].items() if k not in ("track", "weather")}
        sim["tracks"], sim["weathers"] = [], []
        sim.update(kwargs.pop("sim", {}))
        return LatentDriveEnv(
            track=track or self.config["sim"]["track"],
            weather=weather,
            observation="latent",
            sim=sim,
            encoder=self.encoder,
            **kwargs,
        )


def _encoder_folder(name: str, folder: str) -> str:
    """A configuration's ``actor.encoder``: as given when it exists, else in the repository
    (shipped configurations name it relative to the repository's root)."""
    for candidate in (name, os.path.join(_latentdrive.REPOSITORY, name)):
        if os.path.isdir(candidate):
            return candidate
    raise FileNotFoundError(f"{folder}: its encoder {name!r} is not here nor in the repository")


def load_policy(path: str, device: str = "cpu") -> Policy:
    """A policy folder (or a run folder's newest checkpoint) with its configuration."""
    folder = policy_folder(path)
    with open(os.path.join(folder, CONFIG_FILE), "rb") as f:
        config = tomllib.load(f)
    network = q_network(os.path.join(folder, WEIGHTS_FILE), device)
    actions = len(config["sim"]["actions"])
    if network[-1].out_features != actions:
        raise ValueError(
            f"{folder}: the network has {network[-1].out_features} actions, "
            f"its configuration {actions}"
        )
    return Policy(folder, network, config, _encoder_folder(config["actor"]["encoder"], folder))


def evaluate(
    policy: Policy,
    track: str | None = None,
    weather: str = "clear",
    episodes: int = 16,
    seed: int = EVAL_SEED,
) -> dict:
    """Greedy episodes on seeds ``seed``, ``seed + 1``, ...: the figures of
    ``latentdrive eval --json`` (success rate, own-lane fraction, mean |Δsteer|, mean return,
    crash rate, mean length), and each episode's ``(seed, steps, return, success)``."""
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, not {episodes}")
    env = policy.make_env(track, weather)
    rows, totals = [], dict(success=0, lane=0.0, dsteer=0.0, ret=0.0, crash=0, length=0)
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        steps, lane, dsteer, ret, last_steer, done = 0, 0, 0.0, 0.0, 0.0, False
        previous = None  # the previous action, for a network that sees it
        while not done:
            previous = policy.act(obs, previous=previous)
            obs, reward, terminated, truncated, info = env.step(previous)
            ret += reward
            lane += info["own_lane"]
            dsteer += abs(info["steer"] - last_steer) if steps else 0.0
            last_steer, steps, done = info["steer"], steps + 1, terminated or truncated
        success = truncated and not terminated and steps >= env._sim.max_episode_steps
        rows.append((seed + k, steps, ret, success))
        totals["success"] += success
        totals["crash"] += bool(info["crashed"])
        totals["lane"] += lane / steps
        totals["dsteer"] += dsteer / (max(steps, 2) - 1)
        totals["ret"] += ret
        totals["length"] += steps
    return {
        "episodes": episodes,
        "success_rate": totals["success"] / episodes,
        "own_lane_fraction": totals["lane"] / episodes,
        "mean_abs_dsteer": totals["dsteer"] / episodes,
        "mean_return": totals["ret"] / episodes,
        "crash_rate": totals["crash"] / episodes,
        "mean_length": totals["length"] / episodes,
        "track": track or policy.config["sim"]["track"],
        "weather": weather,
        "per_episode": rows,
    }
