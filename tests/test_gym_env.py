"""The Gymnasium wrapper: the env checker, an expert drive through it, determinism."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from rgdagger.collect.gym_env import ENV_ID, DrivingEnv


def test_env_checker_passes():
    check_env(DrivingEnv(kind="train", duration_s=4.0), skip_render_check=True)


def test_registered_and_expert_drives_without_falls():
    env = gym.make(ENV_ID, kind="test", duration_s=8.0)
    obs, info = env.reset(seed=1, options={"track_index": 0})
    assert obs.shape == (66, 200, 3) and obs.dtype == np.uint8
    assert set(info) >= {"signal_lane", "signal_orient", "fall", "expert_action", "track_id"}
    assert info["track_id"].startswith("test-0000")
    steps, total, falls = 0, 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(info["expert_action"])
        steps, total, falls = steps + 1, total + reward, falls + info["fall"]
        assert not terminated
        if truncated:
            break
    assert steps == 40  # 8 s at 5 Hz
    assert falls == 0
    # progress per metre driven is close to 1 when following the road
    assert 0.95 * steps < total < 1.01 * steps


def test_same_seed_same_observations():
    a, b = DrivingEnv(duration_s=2.0), DrivingEnv(duration_s=2.0)
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    assert np.array_equal(oa, ob)
    for steer in (0.3, -0.2, 0.5):
        assert np.array_equal(a.step([steer])[0], b.step([steer])[0])


def test_full_lock_falls_and_is_penalised():
    env = DrivingEnv(duration_s=20.0)
    env.reset(seed=0, options={"track_index": 3})
    rewards = [env.step([1.0])[1] for _ in range(20)]
    assert min(rewards) < -5  # a fall costs FALL_PENALTY


def test_bad_input_is_named():
    env = DrivingEnv(duration_s=2.0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"1\.5"):
        env.step([1.5])
    with pytest.raises(ValueError, match="kind"):
        DrivingEnv(kind="highway")
