"""The Gymnasium environments: the API checker on every id and observation, determinism,
and clear errors for bad input."""

import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import latentdrive
from latentdrive.env import OBSERVATIONS, env_id


def make(track="right-turn", **kw):
    return gym.make(env_id(track), disable_env_checker=True, **kw).unwrapped


@pytest.mark.parametrize("track", latentdrive.tracks())
@pytest.mark.parametrize("observation", OBSERVATIONS)
def test_every_id_and_observation_passes_the_checker(track, observation):
    env = make(track, observation=observation)
    check_env(env, skip_render_check=True)
    assert env.action_space.n == len(env._sim.actions)


def test_ids_cover_every_track_family():
    ids = set(gym.registry)
    for track in latentdrive.tracks():
        assert env_id(track) in ids
    assert "LatentDrive/RightTurn-v0" in ids and "LatentDrive/LeftTurn-v0" in ids


def rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [(obs.copy(), info["seed"], info["track"])]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs.copy(), reward, terminated, truncated, info["l"], info["r"]))
        if terminated or truncated:
            break
    return out


def same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            if isinstance(u, np.ndarray):
                np.testing.assert_array_equal(u, v)
            else:
                assert u == v


def test_the_same_seed_drives_the_same_episode():
    actions = [1, 2, 2, 0, 1, 1, 2, 0, 0, 1] * 3
    a = rollout(make(observation="latent"), 7, actions)
    b = rollout(make(observation="latent"), 7, actions)
    same(a, b)
    c = rollout(make(observation="latent"), 8, actions)
    assert not np.array_equal(a[0][0], c[0][0]), "seeds 7 and 8 gave the same first frame"
    # Reset to the same seed on one env: the same episode again.
    env = make(observation="rgb")
    same(rollout(env, 5, actions[:10]), rollout(env, 5, actions[:10]))


def test_an_episode_ends_as_gymnasium_means_it():
    env = make(observation="rgb", steering=[-1.0, 1.0])
    env.reset(seed=1)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(1)  # hard right: off the road soon
        steps += 1
    assert terminated and not truncated, (steps, info)
    assert info["r"] > 0 or info["crashed"], info
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


def test_options_reach_the_simulator():
    env = make(observation="rgb+labels", weather="night", steering=[-0.5, 0.0, 0.25, 0.5])
    obs, info = env.reset(seed=2)
    assert env.action_space.n == 4
    assert info["weather"] == "night" and info["track"] == "right-turn"
    assert obs["labels"].max() < 13 and obs["rgb"].shape == (128, 128, 3)
    clear = make(observation="rgb").reset(seed=2)[0]
    assert obs["rgb"].mean() < 0.5 * clear.mean(), "night is not darker than clear"


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"track": "moon-base"}, ValueError, "track"),
        ({"weather": "hail"}, ValueError, "weather"),
        ({"observation": "depth"}, ValueError, "observation"),
        ({"steering": []}, ValueError, "actions"),
        ({"sim": {"no_such_key": 1}}, ValueError, "no_such_key"),
        ({"encoder": "/nonexistent"}, ValueError, "encoder"),
        ({"render_mode": "human"}, ValueError, "render_mode"),
    ],
)
def test_bad_options_are_python_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        latentdrive.LatentDriveEnv(**kwargs)


def test_bad_actions_and_seeds_are_python_errors():
    env = make(observation="rgb")
    env.reset(seed=0)
    for bad in (3, -1, 1.5, "left"):
        with pytest.raises(ValueError):
            env.step(bad)
    with pytest.raises((ValueError, OverflowError, gym.error.Error)):
        env.reset(seed=-4)


def test_the_label_encoder_reads_labels_the_same_in_every_weather():
    # models/encoder-ceiling reads the true label image (the privileged driver's latent):
    # the same track seed gives the same latent in clear weather and at night.
    ceiling = os.path.join(latentdrive.REPOSITORY, "models", "encoder-ceiling")
    clear = make(observation="latent", encoder=ceiling).reset(seed=4)[0]
    night = make(observation="latent", encoder=ceiling, weather="night").reset(seed=4)[0]
    np.testing.assert_array_equal(clear, night)
    default = make(observation="latent").reset(seed=4)[0]
    default_night = make(observation="latent", weather="night").reset(seed=4)[0]
    assert not np.array_equal(default, default_night)
