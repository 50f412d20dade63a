"""stable-baselines3 pieces (the ``sb3`` extra): the Fig. 3.3 features extractor, the expert
as an SB3 policy, and the BC example in examples/ (small enough for a test)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.vec_env import DummyVecEnv

from rgdagger.collect.gym_env import ENV_ID
from rgdagger.collect.sb3 import ExpertPolicy, PilotNetExtractor, SB3Steering
from rgdagger.train.model import PilotNet, parameter_count

ROOT = Path(__file__).resolve().parents[1]
OBS = gym.spaces.Box(0, 255, (66, 200, 3), np.uint8)


def _example():
    spec = importlib.util.spec_from_file_location("sb3_bc_example", ROOT / "examples/sb3_bc.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["sb3_bc_example"] = module
    spec.loader.exec_module(module)
    return module


def test_extractor_is_fig_3_3_up_to_its_last_hidden_layer():
    torch.manual_seed(0)
    ext = PilotNetExtractor(OBS).eval()
    ours = PilotNet().eval()
    missing, _ = ours.load_state_dict(ext.net.state_dict(), strict=False)  # the same layers
    assert missing == ["out.weight", "out.bias"]  # the policy's action head is Fig. 3.3's out
    frames = torch.randint(0, 256, (3, 66, 200, 3), dtype=torch.uint8)
    feats = ext(frames.float() / 255.0)  # as SB3 preprocesses uint8 images
    assert feats.shape == (3, 10) and ext.features_dim == 10
    x = torch.relu(ours.fc1(ours.features(frames)))
    x = torch.relu(ours.fc3(torch.relu(ours.fc2(x))))
    assert torch.allclose(feats, x, atol=1e-5)
    # Fig. 3.3's output layer applied to the features is our network's output
    assert torch.allclose(ours.out(feats).squeeze(1), ours(frames), atol=1e-5)
    assert parameter_count(ext) + 10 + 1 == parameter_count(ours)
    # channels first (VecTransposeImage) reads the same pixels
    chw = PilotNetExtractor(gym.spaces.Box(0, 255, (3, 66, 200), np.uint8)).eval()
    chw.load_state_dict(ext.state_dict())
    assert torch.allclose(chw(frames.permute(0, 3, 1, 2).float() / 255.0), feats, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        PilotNetExtractor(gym.spaces.Box(0, 255, (64, 64, 3), np.uint8))


def test_policy_with_extractor_has_fig_3_3_parameters_plus_heads():
    example = _example()
    policy = example.make_policy()
    assert policy.action_net.in_features == 10  # Fig. 3.3's output layer's place
    fig = parameter_count(PilotNet())  # the action head is Fig. 3.3's output layer
    value_head, log_std = 10 + 1, 1
    assert parameter_count(policy) == fig + value_head + log_std


def test_expert_policy_answers_for_the_envs_last_observations():
    def make(i):
        return lambda: gym.wrappers.RecordEpisodeStatistics(
            gym.make(ENV_ID, duration_s=2.0, track_index=i)
        )

    venv = DummyVecEnv([make(0), make(1)])
    policy = ExpertPolicy(venv)
    obs = venv.reset()
    for _ in range(4):
        acts, _ = policy.predict(obs, deterministic=True)
        wanted = np.stack([e.unwrapped.expert_action() for e in venv.envs])
        assert acts.shape == (2, 1) and np.array_equal(acts, wanted)
        obs, _, _, infos = venv.step(acts)
        assert np.array_equal(policy.predict(obs)[0], np.stack([i["expert_action"] for i in infos]))
    with pytest.raises(ValueError, match="batch of 1"):
        policy.predict(obs[:1])
    venv.close()


def test_bc_example_learns_and_is_seeded(tmp_path, monkeypatch):
    example = _example()
    data = example.collect(60, seed=0)
    assert data.obs.shape == (60, 66, 200, 3) and data.acts.shape == (60, 1)
    env = gym.make(ENV_ID, kind="base", track_index=0, duration_s=12.0)
    obs, info = env.reset(seed=0)
    assert np.array_equal(data.obs[0], obs) and np.array_equal(data.acts[0], info["expert_action"])
    out = tmp_path / "p.safetensors"
    res = example.run(steps=60, epochs=4, out=out, seed=3)
    assert res["last_loss"] < res["first_loss"]
    again = example.run(steps=60, epochs=4, out=tmp_path / "q.safetensors", seed=3)
    assert again["last_loss"] == res["last_loss"]
    assert out.read_bytes() == (tmp_path / "q.safetensors").read_bytes()
    monkeypatch.setenv("RGDAGGER_SB3_POLICY", str(out))
    steering = example.load()
    assert isinstance(steering, SB3Steering)
    frames = data.obs[:5]
    batch = steering.predict_batch(frames)
    assert batch.shape == (5,) and np.all(np.abs(batch) <= 1.0)
    assert steering.predict(frames[2]) == pytest.approx(float(batch[2]), abs=1e-6)


def test_bc_example_drives_through_evaluate_policy(tmp_path, monkeypatch):
    from rgdagger.datasets.log import LogReader
    from rgdagger.evaluate.__main__ import main as evaluate_main

    example = _example()
    weights = tmp_path / "p.safetensors"
    example.run(steps=40, epochs=1, out=weights, seed=0)
    monkeypatch.setenv("RGDAGGER_SB3_POLICY", str(weights))
    out = tmp_path / "test.mcap"
    code = evaluate_main(["drive", "--policy", f"{ROOT / 'examples/sb3_bc.py'}:load",
                          "--algo", "sb3-bc", "--iteration", "1", "--out", str(out),
                          "--no-progress", "--set", "tracks.test_seconds=4"])  # fmt: skip
    assert code == 0
    steps = LogReader(out).steps_frame()
    assert steps.height == 20 and (steps["controller"] == "novice").all()
    assert LogReader(out).metadata.algorithm == "sb3-bc"


_SUBPROC = """
from functools import partial

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import SubprocVecEnv

if __name__ == "__main__":  # spawn runs this file again in each worker
    from rgdagger.collect.sb3 import ExpertPolicy

    make = partial(gym.make, "rgdagger:rgdagger/Driving-v0", duration_s=2.0)
    venv = SubprocVecEnv([make, make], start_method="spawn")
    policy = ExpertPolicy(venv)
    obs = venv.reset()
    for _ in range(3):
        obs, _, _, infos = venv.step(policy.predict(obs)[0])
    acts = policy.predict(obs)[0]
    print(np.array_equal(acts, np.stack([i["expert_action"] for i in infos])))
    venv.close()
"""


def test_expert_policy_through_subprocess_envs(tmp_path):
    """``env_method`` reaches ``expert_action`` in spawned workers, under gym.make's wrappers."""
    import subprocess

    script = tmp_path / "subproc.py"
    script.write_text(_SUBPROC)
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True"]
