"""The shipped policies in PyTorch: the loaded network gives the Rust policy's Q-values, and
greedy evaluation in the Gymnasium environment reproduces ``latentdrive eval`` episode for
episode."""

import json
import os
import subprocess
import tempfile

import numpy as np
import pytest

import latentdrive
from latentdrive import _latentdrive
from latentdrive.policy import EVAL_SEED, evaluate, load_policy, read_safetensors

MODELS = os.path.join(latentdrive.REPOSITORY, "models")
POLICIES = sorted(p for p in os.listdir(MODELS) if p.startswith("policy-"))


def latentdrive_binary() -> str:
    """The CLI the package was built beside (scripts/test-python.sh sets $LATENTDRIVE_BIN)."""
    path = os.environ.get("LATENTDRIVE_BIN") or os.path.join(
        os.environ.get("CARGO_TARGET_DIR", os.path.expanduser("~/.cache/latentdrive/target")),
        "release",
        "latentdrive",
    )
    assert os.access(path, os.X_OK), f"no latentdrive binary at {path}: cargo build --release"
    return path


@pytest.mark.parametrize("name", POLICIES)
def test_the_torch_network_gives_the_rust_q_values(name):
    folder = os.path.join(MODELS, name)
    policy = load_policy(folder)
    rng = np.random.default_rng(3)
    latents = rng.normal(0, 2, (256, 64)).astype(np.float32)
    # A network that sees the previous action takes it one-hot after each latent.
    previous = rng.integers(0, len(policy.actions), 256) if policy.sees_previous_action else None
    rows = latents
    if previous is not None:
        rows = np.concatenate([latents, np.eye(len(policy.actions))[previous]], axis=1)
    rows = rows.astype("<f4")
    rust = np.frombuffer(_latentdrive.q_values(folder, rows.tobytes()), "<f4")
    rust = rust.reshape(256, len(policy.actions))
    import torch

    with torch.no_grad():
        q = policy.network(torch.from_numpy(rows)).numpy()
    # The same network to float rounding (the sums run in another order: a few 1e-5 of the
    # values' scale where terms cancel).
    np.testing.assert_allclose(q, rust, rtol=0, atol=1e-4 * np.abs(rust).max())
    # The same greedy actions, but where two Q-values are within that rounding of each other.
    top2 = np.sort(rust, axis=1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > 1e-3 * np.abs(rust).max()
    assert clear.sum() > 200
    assert (policy.act(latents, previous=previous)[clear] == rust.argmax(axis=1)[clear]).all()
    first = None if previous is None else int(previous[0])
    assert policy.act(latents[0], previous=first) == int(q[0].argmax())


def test_a_bad_weights_file_is_a_python_error(tmp_path):
    good = open(os.path.join(MODELS, POLICIES[0], "online.safetensors"), "rb").read()
    for i, bad in enumerate([b"", good[:100], b"\xff" * 8 + good[8:], good[:-40]]):
        path = tmp_path / f"bad{i}.safetensors"
        path.write_bytes(bad)
        with pytest.raises(ValueError):
            read_safetensors(str(path))
    with pytest.raises(FileNotFoundError, match="neither a policy folder"):
        load_policy(str(tmp_path))
    with pytest.raises(ValueError):
        _latentdrive.q_values(os.path.join(MODELS, POLICIES[0]), b"\0" * 10)


def test_a_shipped_policy_loads_by_its_repository_path_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    policy = load_policy("models/policy-best-right-turn")
    assert policy.actions == [-0.4, -0.2, 0.0, 0.2, 0.4]
    assert os.path.isdir(policy.encoder)
    assert [m.out_features for m in policy.network if hasattr(m, "out_features")] == [100, 50, 25, 15, 8, 5]


def cli_eval(policy: str, track: str, weather: str, episodes: int) -> dict:
    """`latentdrive eval --json`, one environment at a time (as the Python env encodes)."""
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write("[eval]\nenvs = 1\nlanes = 1\n")
    out = subprocess.run(
        [latentdrive_binary(), "--config", f.name, "eval", "--checkpoint", policy,
         "--track", track, "--weather", weather, "--episodes", str(episodes), "--json"],
        cwd=latentdrive.REPOSITORY, capture_output=True, text=True, timeout=600, check=False,
    )
    os.unlink(f.name)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


@pytest.mark.parametrize(
    "name, track, weather, episodes",
    [
        ("policy-best-right-turn", "right-turn", "clear", 4),
        ("policy-best-left-turn", "left-turn", "sunset", 2),
        # It sees the previous action: the Python loop must hand it over as the Rust one does.
        ("policy-general", "town", "night", 2),
    ],
)
def test_greedy_evaluation_reproduces_latentdrive_eval(name, track, weather, episodes):
    folder = os.path.join(MODELS, name)
    ours = evaluate(load_policy(folder), track, weather, episodes, seed=EVAL_SEED)
    theirs = cli_eval(folder, track, weather, episodes)
    assert ours["episodes"] == theirs["episodes"] == episodes
    for key in ("success_rate", "crash_rate", "mean_length"):
        assert ours[key] == theirs[key], (key, ours, theirs)
    for key in ("mean_return", "own_lane_fraction", "mean_abs_dsteer"):
        assert ours[key] == pytest.approx(theirs[key], rel=1e-6, abs=1e-9), (key, ours, theirs)
    assert [row[0] for row in ours["per_episode"]] == list(range(EVAL_SEED, EVAL_SEED + episodes))


def _write_safetensors(path, tensors: dict, architecture: str) -> None:
    """A safetensors file of float32 tensors (the format: header length, JSON header, data)."""
    header, body = {"__metadata__": {"architecture": architecture}}, b""
    for name, value in tensors.items():
        data = np.ascontiguousarray(value, dtype="<f4").tobytes()
        header[name] = {
            "dtype": "F32",
            "shape": list(value.shape),
            "data_offsets": [len(body), len(body) + len(data)],
        }
        body += data
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(len(text).to_bytes(8, "little") + text + body)


def test_a_network_that_sees_the_previous_action_gets_it_one_hot(tmp_path):
    # One layer, 64 + 3 inputs to 3 actions: zero but for an identity from the one-hot of the
    # previous action (it repeats it), and a small pull of latent[0] toward action 2.
    weight = np.zeros((67, 3), np.float32)
    weight[64 + np.arange(3), np.arange(3)] = 1.0
    weight[0, 2] = 0.1
    _write_safetensors(
        tmp_path / "online.safetensors",
        {"layers.0.weight": weight, "layers.0.bias": np.zeros(3, np.float32)},
        "mlp 67-3 relu",
    )
    (tmp_path / "config.toml").write_text(
        '[sim]\nactions = [-0.4, 0.0, 0.4]\n[actor]\nencoder = "models/encoder-default"\n'
        "[learner]\nhidden = []\nprevious_action = true\n"
    )
    policy = load_policy(str(tmp_path))
    assert policy.sees_previous_action
    latent = np.zeros(64, np.float32)
    assert [policy.act(latent, previous=k) for k in range(3)] == [0, 1, 2]
    # No previous action (an episode's first step): all zeros, ties go to the first action.
    assert policy.act(latent) == 0
    assert list(policy.act(np.zeros((3, 64)), previous=[2, 0, 1])) == [2, 0, 1]
    # The Rust policy takes the same rows: the latent, then the previous action one-hot.
    rows = np.random.default_rng(1).normal(0, 2, (4, 64))
    rows = np.concatenate([rows, np.eye(3)[[0, 1, 2, 0]]], axis=1).astype("<f4")
    rust = np.frombuffer(_latentdrive.q_values(str(tmp_path), rows.tobytes()), "<f4")
    import torch

    with torch.no_grad():
        q = policy.network(torch.from_numpy(rows)).numpy()
    np.testing.assert_allclose(q, rust.reshape(4, 3), rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="rows of 67"):
        _latentdrive.q_values(str(tmp_path), np.zeros(64, "<f4").tobytes())
