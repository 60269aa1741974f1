"""LatentDrive's driving simulator as Gymnasium environments.

>>> import gymnasium as gym, latentdrive
>>> env = gym.make("LatentDrive/RightTurn-v0", observation="latent", weather="clear")
>>> obs, info = env.reset(seed=3)

Every track family is registered as ``LatentDrive/<Track>-v0`` (``RightTurn``, ``LeftTurn``,
...); keyword options are those of :class:`latentdrive.env.LatentDriveEnv`.
``gym.make_vec(id, num_envs=8, vectorization_mode="vector_entry_point")`` gives
:class:`latentdrive.vector.LatentDriveVectorEnv`: the Rust vector env, one render for all.
"""

import gymnasium

from . import _latentdrive
from .env import LatentDriveEnv, env_id
from .vector import LatentDriveVectorEnv

__all__ = ["LatentDriveEnv", "LatentDriveVectorEnv", "env_id", "tracks", "weathers", "REPOSITORY"]

REPOSITORY = _latentdrive.REPOSITORY


def tracks():
    """The track families, by their configuration names (``right-turn``, ...)."""
    return list(_latentdrive.tracks())


def weathers():
    """The weather presets, by their configuration names (``clear``, ``night``, ...)."""
    return list(_latentdrive.weathers())


for _track in tracks():
    gymnasium.register(
        id=env_id(_track),
        entry_point="latentdrive.env:LatentDriveEnv",
        vector_entry_point="latentdrive.vector:LatentDriveVectorEnv",
        kwargs={"track": _track},
    )
