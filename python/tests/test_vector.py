"""The vector environment: spaces, equality with N single environments on the same seeds,
and the same-step autoreset."""

import gymnasium as gym
import numpy as np
import pytest

import latentdrive
from latentdrive.env import env_id


def single(seed, actions, **kw):
    env = latentdrive.LatentDriveEnv(**kw)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        out.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("observation", ["latent", "rgb"])
def test_each_vector_env_drives_what_a_single_env_drives(observation):
    n, seed, steps = 3, 11, 12
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 3, size=(steps, n))
    vec = latentdrive.LatentDriveVectorEnv(num_envs=n, observation=observation)
    assert vec.observation_space.shape[0] == n
    obs, infos = vec.reset(seed=seed)
    assert list(infos["seed"]) == [seed + i for i in range(n)]
    assert vec.observation_space.contains(obs)
    trail = [[obs[i]] for i in range(n)]
    for t in range(steps):
        obs, rewards, terminated, truncated, _ = vec.step(actions[t])
        assert not (terminated.any() or truncated.any()), "an episode ended this early"
        for i in range(n):
            trail[i].append((obs[i], rewards[i], terminated[i], truncated[i]))
    # The simulation is the same bit for bit; latents encoded in a batch of 3 differ from
    # those encoded one by one in their last bits (the matrix products block differently).
    def check(a, b):
        if observation == "latent":
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)
        else:
            np.testing.assert_array_equal(a, b)

    for i in range(n):
        alone = single(seed + i, actions[:, i], observation=observation)
        check(alone[0], trail[i][0])
        for (o1, r1, te1, tr1), (o2, r2, te2, tr2) in zip(alone[1:], trail[i][1:]):
            check(o1, o2)
            assert (r1, te1, tr1) == (r2, te2, tr2)


def test_an_ended_episode_is_reset_in_the_same_step():
    vec = latentdrive.LatentDriveVectorEnv(num_envs=2, observation="rgb", steering=[-1.0, 1.0])
    vec.reset(seed=4)
    for _ in range(500):
        obs, _, terminated, truncated, infos = vec.step(np.array([1, 1]))
        if (terminated | truncated).any():
            break
    done = terminated | truncated
    assert done.any(), "hard right never left the road"
    i = int(np.flatnonzero(done)[0])
    assert infos["_final_obs"][i] and infos["final_obs"][i].shape == (128, 128, 3)
    assert infos["final_info"][i]["terminated"] or infos["final_info"][i]["truncated"]
    # The returned observation is the new episode's first frame, not the final one.
    assert not np.array_equal(obs[i], infos["final_obs"][i])
    # And the env steps on.
    vec.step(np.array([0, 0]))


def test_make_vec_uses_the_rust_vector_env():
    vec = gym.make_vec(env_id("left-turn"), num_envs=2, vectorization_mode="vector_entry_point")
    assert isinstance(vec.unwrapped, latentdrive.LatentDriveVectorEnv)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2, 64) and obs.dtype == np.float32


def test_bad_vector_input_is_a_python_error():
    vec = latentdrive.LatentDriveVectorEnv(num_envs=2, observation="rgb")
    vec.reset(seed=0)
    with pytest.raises(ValueError):
        vec.step(np.array([0, 7]))
    with pytest.raises(ValueError):
        vec.step(np.array([0]))
    with pytest.raises(ValueError):
        vec.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError):
        latentdrive.LatentDriveVectorEnv(num_envs=0)
