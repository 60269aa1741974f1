"""The Gymnasium environment around LatentDrive's Rust simulator."""

from __future__ import annotations

import os
import tempfile
import tomllib
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from . import _latentdrive

IMAGE = 128
LATENT = 64
NUM_CLASSES = 13
OBSERVATIONS = ("latent", "rgb", "rgb+labels")


def env_id(track: str) -> str:
    """``right-turn`` -> ``LatentDrive/RightTurn-v0``."""
    return "LatentDrive/" + "".join(p.capitalize() for p in track.split("-")) + "-v0"


def _runtime_dir():
    """Mesa's Vulkan loader wants a runtime folder; make one if the session has none."""
    if not os.environ.get("XDG_RUNTIME_DIR"):
        os.environ["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="latentdrive-runtime-")


def default_encoder() -> str:
    """The shipped default encoder (``$LATENTDRIVE_ENCODER``, else the repository's)."""
    return os.environ.get(
        "LATENTDRIVE_ENCODER",
        os.path.join(_latentdrive.REPOSITORY, "models", "encoder-default"),
    )


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def _toml(table: dict, prefix: str = "") -> str:
    """A TOML document of nested tables of scalars and lists (what a configuration holds)."""
    lines, subtables = [], []
    for key, value in table.items():
        if isinstance(value, dict):
            subtables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    out = "\n".join(lines)
    for key, value in subtables:
        name = f"{prefix}.{key}" if prefix else key
        out += f"\n[{name}]\n" + _toml(value, name)
    return out + "\n"


class LatentDriveEnv(gymnasium.Env):
    """One car on one of LatentDrive's tracks, seen by its 128x128 camera.

    Keyword options (each also a key of the TOML configuration, ``[sim]`` unless said):

    - ``track``: a track family (``latentdrive.tracks()``);
    - ``weather``: a weather preset (``latentdrive.weathers()``), default ``clear``;
    - ``observation``: ``"latent"`` (the 64 floats of the encoder, float32), ``"rgb"``
      (128x128x3 uint8) or ``"rgb+labels"`` (a Dict of both; labels are 128x128 class ids);
    - ``steering``: the action set's steering values (``sim.actions``), normalized -1 to 1;
    - ``reward``: the reward (``sim.reward``: ``paper`` or ``barrier-aware``);
    - ``sim``: any other ``[sim]`` keys, as a dict;
    - ``config``: a TOML configuration file to start from (its ``[sim]`` is then overridden);
    - ``encoder``: the model folder of the encoder for ``"latent"`` (default: the shipped
      ``models/encoder-default``, or ``$LATENTDRIVE_ENCODER``);
    - ``render_mode``: ``"rgb_array"`` returns the camera image from ``render()``.

    ``reset(seed=s)`` drives the track built from seed ``s`` (the same episode
    ``latentdrive`` drives for that seed); a reset without a seed draws the next track seed
    from the environment's generator. ``terminated``: a crash or leaving the road;
    ``truncated``: the step limit (500 by default). ``info`` carries ``l``, ``r``,
    ``own_lane``, ``crashed``, ``track``, ``weather``, ``seed`` and more.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        track: str = "right-turn",
        weather: str = "clear",
        observation: str = "latent",
        steering: list[float] | None = None,
        reward: str | None = None,
        sim: dict | None = None,
        config: str | None = None,
        encoder: str | None = None,
        render_mode: str | None = None,
    ):
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, not {observation!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self.observation_kind = observation
        self.render_mode = render_mode
        _runtime_dir()
        self._sim = _latentdrive.Sim(
            make_config(track, weather, steering, reward, sim, config),
            1,
            (encoder or default_encoder()) if observation == "latent" else None,
        )
        self.action_space = spaces.Discrete(len(self._sim.actions))
        self.observation_space = observation_space(observation)
        self._over = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        track_seed = seed if seed is not None else int(self.np_random.integers(0, 2**63))
        if track_seed < 0:
            raise ValueError(f"seed must not be negative, not {track_seed}")
        self._sim.reset(0, track_seed)
        self._over = False
        return self._observation(), self._sim.info(0)

    def step(self, action):
        if self._over:
            raise RuntimeError("the episode is over: call reset() first")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        self._sim.step([int(action)])
        info = self._sim.info(0)
        terminated, truncated = bool(info["terminated"]), bool(info["truncated"])
        self._over = terminated or truncated
        return self._observation(), float(info["reward"]), terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            return _image(self._sim.rgb(0), 3)
        return None

    def _observation(self):
        if self.observation_kind == "latent":
            return np.frombuffer(self._sim.latents(), dtype="<f4").astype(np.float32)
        rgb = _image(self._sim.rgb(0), 3)
        if self.observation_kind == "rgb":
            return rgb
        return {"rgb": rgb, "labels": _image(self._sim.labels(0), 1)}


def _image(data: bytes, channels: int) -> np.ndarray:
    shape = (IMAGE, IMAGE, channels) if channels > 1 else (IMAGE, IMAGE)
    return np.frombuffer(data, dtype=np.uint8).reshape(shape).copy()


def observation_space(kind: str) -> spaces.Space:
    rgb = spaces.Box(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8)
    if kind == "latent":
        return spaces.Box(-np.inf, np.inf, (LATENT,), dtype=np.float32)
    if kind == "rgb":
        return rgb
    labels = spaces.Box(0, NUM_CLASSES - 1, (IMAGE, IMAGE), dtype=np.uint8)
    return spaces.Dict({"rgb": rgb, "labels": labels})


def make_config(track, weather, steering, reward, sim, config) -> str:
    """The TOML configuration the options make (validated by the simulator)."""
    table: dict = {}
    if config is not None:
        with open(config, "rb") as f:
            table = tomllib.load(f)
    section = dict(table.get("sim", {}))
    section.update(sim or {})
    section["track"] = track
    section["weather"] = weather
    if steering is not None:
        section["actions"] = [float(s) for s in steering]
    if reward is not None:
        section["reward"] = reward
    table["sim"] = section
    return _toml(table)
