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


# --- registration, the spec, the track choice (#17) --------------------------------------------

_FRESH = (
    "import sys\n"
    "{first}\n"
    "{second}\n"
    "env = gymnasium.make('rgdagger/Driving-v0', duration_s=1.0)\n"
    "obs, info = env.reset(seed=0)\n"
    "assert obs.shape == (66, 200, 3), obs.shape\n"
    "assert env.spec.max_episode_steps == rgdagger.GYM_MAX_EPISODE_STEPS\n"
    "print('ok')\n"
)
_IMPORT_RGDAGGER = (
    "before = set(sys.modules)\n"
    "import rgdagger\n"
    "heavy = sorted({'torch', 'cv2', 'polars', 'mcap', 'typing'} & (set(sys.modules) - before))\n"
    "assert not heavy, heavy"
)


@pytest.mark.parametrize(
    "first, second",
    [("import gymnasium", _IMPORT_RGDAGGER), (_IMPORT_RGDAGGER, "import gymnasium")],
)
def test_import_rgdagger_registers_without_heavy_imports(first, second):
    """``gym.make`` works after ``import rgdagger`` and ``import gymnasium`` in either order,
    and ``import rgdagger`` adds neither torch nor OpenCV (nor Gymnasium when it is not
    loaded; Gymnasium 0.29 imports OpenCV itself)."""
    import subprocess
    import sys

    code = _FRESH.format(first=first, second=second)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
    alone = "import sys, rgdagger; print('gymnasium' in sys.modules, 'typing' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", alone], capture_output=True, text=True)
    assert done.stdout.split() == ["False", "False"], done.stderr


def test_without_rgdagger_the_plain_id_is_unknown_and_module_form_works():
    import subprocess
    import sys

    code = (
        "import gymnasium as gym\n"
        "try:\n"
        "    gym.make('rgdagger/Driving-v0')\n"
        "except gym.error.NamespaceNotFound:\n"
        "    print('unknown')\n"
        "env = gym.make('rgdagger:rgdagger/Driving-v0', duration_s=1.0)\n"
        "print(env.reset(seed=0)[0].shape)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:2] == ["unknown", "(66, 200, 3)"]


_VECTOR_SCRIPT = """
from functools import partial

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv

if __name__ == "__main__":  # spawn runs this file again in every worker, under another name
    make = partial(gym.make, "rgdagger:rgdagger/Driving-v0", duration_s=2.0)
    envs = AsyncVectorEnv([make, make], context="spawn")
    try:
        obs, info = envs.reset(seed=[3, 4])
        assert obs.shape == (2, 66, 200, 3), obs.shape
        steps = 0
        while True:
            obs, reward, _, truncated, info = envs.step(info["expert_action"])
            steps += 1
            assert np.all(reward > 0.9), reward  # the expert follows the road in both
            if truncated.all():
                break
        print(steps, info["track_id"][0] != info["track_id"][1])
    finally:
        envs.close()
"""


def test_module_id_form_in_spawned_async_vector_env(tmp_path):
    """Workers started with ``spawn`` know nothing of the parent's imports: the ``module:id``
    form imports rgdagger (and so registers) in each of them. The script imports no
    rgdagger itself."""
    import subprocess
    import sys

    script = tmp_path / "vector.py"
    script.write_text(_VECTOR_SCRIPT)
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["10", "True"]  # 2 s at 5 Hz; two seeds, two roads


def test_spec_limit_is_the_longest_default_drive():
    import rgdagger
    from rgdagger.collect.tracks import drive_seconds
    from rgdagger.config import Config

    cfg = Config()
    longest = max(drive_seconds(k, cfg.tracks) for k in ("base", "train", "test"))
    assert rgdagger.GYM_MAX_EPISODE_STEPS == round(longest / cfg.sim.dt) == 6000
    env = gym.make(ENV_ID)
    assert env.spec.max_episode_steps == 6000
    assert env.spec.entry_point == "rgdagger.collect.gym_env:DrivingEnv"
    # no OrderEnforcing wrapper (one layer less per step): the env refuses itself
    assert not env.spec.order_enforce
    with pytest.raises(RuntimeError, match=r"reset\(\) before step\(\)"):
        env.step([0.0])


def test_held_out_test_track_is_the_evaluate_drive_road():
    from rgdagger.collect.session import held_out_tracks
    from rgdagger.config import Config

    cfg = Config()
    (road, seconds), *_ = held_out_tracks(cfg)
    env = DrivingEnv(kind="test")
    for seed in (None, 7, 123):  # the seed does not move a chosen track
        env.reset(seed=seed, options={"track_index": 0})
        assert env.track.track_id == road.track_id
        assert np.array_equal(env.track.points, road.points)
    assert env.duration_s == seconds == 900.0
    train = DrivingEnv(kind="train")  # another kind for one episode, by options
    train.reset(options={"kind": "test", "track_index": 0})
    assert train.track.track_id == road.track_id
    train.reset(options={"track_index": 0})
    assert train.track.kind == "train"


def test_seed_picks_the_track():
    env = DrivingEnv(duration_s=2.0)
    ids = []
    for seed in (1, 2, 1):
        env.reset(seed=seed)
        ids.append(env.track.track_id)
    assert ids[0] == ids[2] != ids[1]
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"track": 0})
    with pytest.raises(ValueError, match="kind"):
        env.reset(options={"kind": "highway"})


def test_render_modes():
    with pytest.raises(ValueError, match=r"human.*pygame"):
        DrivingEnv(render_mode="human")
    with pytest.raises(ValueError, match="render_mode"):
        DrivingEnv(render_mode="ansi")
    env = DrivingEnv(duration_s=2.0, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert np.array_equal(frame, obs)  # the camera's 66x200 frame is the observation
    frame[:] = 0
    assert obs.any()  # render returns a copy


@pytest.mark.filterwarnings("ignore:.*HumanRendering wrapper:UserWarning")
def test_human_render_mode_through_make_shows_frames(monkeypatch):
    pytest.importorskip("pygame")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = gym.make(ENV_ID, duration_s=1.0, render_mode="human")
    try:
        env.reset(seed=0)
        env.step([0.0])
        assert type(env).__name__ == "HumanRendering"
    finally:
        env.close()


def test_a_larger_camera_gives_the_network_input_and_renders_its_own_size():
    from rgdagger.config import load_config

    cfg = load_config(overrides=["camera.width=640", "camera.height=480"])
    env = DrivingEnv(config=cfg, duration_s=2.0, render_mode="rgb_array")
    obs, _ = env.reset(seed=0, options={"track_index": 0})
    assert obs.shape == (66, 200, 3) and obs.flags.c_contiguous
    assert env.render().shape == (480, 640, 3)
    assert env.observation_space.contains(env.step([0.0])[0])
