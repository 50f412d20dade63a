"""The CarRacing-v3 world: track conversion, steering/speed conventions, falls, the expert,
and an RG-DAgger iteration through the normal collection path (needs gymnasium[box2d];
the pure-geometry tests run without it)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from rgdagger.collect.carracing import (
    ROAD_WIDTH,
    STEER_LOCK,
    WHEELBASE,
    SpeedHold,
    carracing_network_input,
    closed_curve,
    frames_per_step,
    track_from_tiles,
    wheel_angle,
)
from rgdagger.collect.geometry import wrap_angles
from rgdagger.config import load_config
from rgdagger.config.collect import SimConfig


def _have_box2d() -> bool:
    with warnings.catch_warnings():  # its SWIG bindings warn on import
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            import Box2D  # noqa: F401
        except ImportError:
            return False
    return True


needs_box2d = pytest.mark.skipif(not _have_box2d(), reason="needs the extra gymnasium[box2d]")
pytestmark = pytest.mark.filterwarnings(  # Box2D's SWIG bindings, on import
    "ignore:builtin type .* has no __module__ attribute:DeprecationWarning"
)


def circle_tiles(radius: float = 50.0, step: float = 21 / 6.0) -> np.ndarray:
    """CarRacing-style tiles (alpha, beta, x, y) of a counter-clockwise circle."""
    n = round(2 * math.pi * radius / step)
    a = np.arange(n) * (2 * math.pi / n)
    return np.stack([a, a, radius * np.cos(a), radius * np.sin(a)], axis=1)


# ------------------------------------------------------------------------------ pure parts


def test_frames_per_step_divides_fifty_fps():
    assert [frames_per_step(hz) for hz in (5.0, 10.0, 25.0, 50.0)] == [10, 5, 2, 1]
    for bad in (3.0, 7.0, 100.0):
        with pytest.raises(ValueError, match=r"sim\.control_hz"):
            frames_per_step(bad)


def test_wheel_angle_keeps_sign_and_curvature_and_caps_at_the_lock():
    sim = SimConfig()  # wheelbase 2.7 m, 30 degrees at full steer
    assert wheel_angle(0.0, sim) == 0.0
    # steer 0.3 -> curvature tan(9 deg) / 2.7 = 0.058661 1/m -> atan(0.058661 * 3.24)
    expected = math.atan(math.tan(math.radians(9.0)) / 2.7 * 3.24)
    assert wheel_angle(0.3, sim) == pytest.approx(expected) == pytest.approx(0.18782, abs=1e-5)
    assert wheel_angle(-0.3, sim) == pytest.approx(-expected)  # > 0 left, < 0 right
    assert wheel_angle(1.0, sim) == STEER_LOCK and wheel_angle(-1.0, sim) == -STEER_LOCK
    assert math.isclose(WHEELBASE, 3.24)
    for bad in (1.5, math.nan):
        with pytest.raises(ValueError, match="steering"):
            wheel_angle(bad, sim)


def test_speed_hold_decision_table():
    hold = SpeedHold(gas_gain=0.5, brake_gain=0.05, dead_band=0.05, max_brake=0.5)
    assert hold(1.0) == (0.5, 0.0)  # 1 m/s slow: half gas
    assert hold(4.0) == (1.0, 0.0)  # gas clipped at 1
    assert hold(0.0) == (0.0, 0.0)
    assert hold(-0.04) == (0.0, 0.0)  # inside the dead band: coast
    assert hold(-2.0) == (0.0, pytest.approx(0.1))  # 2 m/s fast: brake 0.1
    assert hold(-100.0) == (0.0, 0.5)  # capped, never locks the wheels


def test_circle_becomes_a_uniform_open_track_over_whole_laps():
    r = 50.0
    loop = track_from_tiles(
        circle_tiles(r), min_length_m=400.0, track_id="cr-x", kind="test", seed=7
    )
    tr = loop.track
    assert (tr.track_id, tr.kind, tr.seed, tr.theme) == ("cr-x", "test", 7, "carracing")
    assert tr.width == pytest.approx(ROAD_WIDTH) == pytest.approx(13.3333, abs=1e-4)
    # the inscribed 90-gon is 0.2 % shorter than the circle
    assert loop.lap_length == pytest.approx(2 * math.pi * r, rel=3e-3)
    assert loop.start_s == loop.lap_length  # one lap before the start
    assert tr.length >= loop.start_s + 400.0 and loop.laps == pytest.approx(3.0, abs=1e-2)
    step = np.hypot(*np.diff(tr.points, axis=0).T)
    assert np.allclose(step, 0.5, atol=2e-4)  # uniform, across the lap joins too
    assert np.allclose(np.hypot(*tr.points.T), r, atol=0.1)
    # counter-clockwise: the road direction is the polar angle + 90 degrees, smoothly
    polar = np.arctan2(tr.points[:, 1], tr.points[:, 0])
    assert np.abs(wrap_angles(tr.heading - polar - math.pi / 2)).max() < 0.01
    dh = np.abs(wrap_angles(np.diff(tr.heading)))
    assert dh.max() < 1.5 * 0.5 / r
    # the car's start (the first tile) is on the road at start_s
    k = round(loop.start_s / tr.spacing)
    assert np.hypot(*(tr.points[k] - (r, 0.0))) < 0.3


def test_closed_curve_smooths_kinks_and_rejects_bad_input():
    square = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]])
    curve = closed_curve(square, step=0.25, smooth_m=1.0)
    d = np.diff(np.vstack([curve, curve[:1]]), axis=0)
    turn = wrap_angles(np.diff(np.arctan2(d[:, 1], d[:, 0])))
    assert turn.sum() == pytest.approx(2 * math.pi, abs=0.2)  # once round, anticlockwise
    assert np.abs(turn).max() < 0.25  # each 90-degree corner spread over a few metres
    for corner in square:  # corners cut inwards, sides kept
        assert np.hypot(*(curve - corner).T).min() > 0.2
    assert np.abs(curve - (10.0, 0.0)).sum(axis=1).min() < 0.01
    with pytest.raises(ValueError, match="N>=3"):
        closed_curve(square[:2])
    with pytest.raises(ValueError, match="zero-length"):
        closed_curve(np.vstack([square, square[-1:]]))
    with pytest.raises(ValueError, match=r"\(N, 4\) tiles"):
        track_from_tiles(square, min_length_m=10.0, track_id="x", kind="train", seed=0)


def test_network_input_drops_the_indicator_bar():
    obs = np.zeros((96, 96, 3), np.uint8)
    obs[:84] = 200  # the view; rows 84.. are the black indicator bar
    net = carracing_network_input(obs)
    assert net.shape == (66, 200, 3) and net.dtype == np.uint8 and (net == 200).all()
    assert carracing_network_input(net) is net
    with pytest.raises(ValueError, match="96x96"):
        carracing_network_input(np.zeros((48, 64, 3), np.uint8))


# ------------------------------------------------------------------------- on CarRacing


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides=["tracks.train_tracks=1", "tracks.train_seconds=6"])


@pytest.fixture(scope="module")
def world(cfg):
    from rgdagger.collect.carracing import CarRacingWorld

    w = CarRacingWorld(3, 40.0, cfg)
    yield w
    w.close()


def expert_drive(world, cfg, steps: int):
    from rgdagger.collect.experts import make_expert

    expert = make_expert(cfg.expert, cfg.sim)
    expert.reset(world.track, np.random.default_rng(0))
    return [world.step(expert.act(world.expert_view(), True)) for _ in range(steps)]


@needs_box2d
def test_constants_match_the_installed_carracing(world):
    from gymnasium.envs.box2d import car_dynamics, car_racing

    from rgdagger.collect.carracing import FPS

    assert FPS == car_racing.FPS and pytest.approx(2 * car_racing.TRACK_WIDTH) == ROAD_WIDTH
    front, rear = car_dynamics.WHEELPOS[0][1], car_dynamics.WHEELPOS[2][1]
    assert pytest.approx((front - rear) * car_dynamics.SIZE) == WHEELBASE
    joint = world.env.unwrapped.car.wheels[0].joint
    assert pytest.approx(joint.upperLimit) == STEER_LOCK
    assert pytest.approx(-joint.lowerLimit) == STEER_LOCK


@needs_box2d
def test_track_follows_carracing_tiles(world):
    tiles = np.asarray(world.env.unwrapped.track)
    tr, geo = world.track, world.geometry
    assert tr.width == pytest.approx(ROAD_WIDTH)
    assert np.allclose(np.hypot(*np.diff(tr.points, axis=0).T), 0.5, atol=2e-3)
    assert np.abs(wrap_angles(np.diff(tr.heading))).max() < 0.1  # no kinks
    # every tile centre lies on our centreline, and its beta + 90 deg is the road direction
    proj = geo.project_many(tiles[:, 2:4], yaw=tiles[:, 1] + math.pi / 2)
    assert np.abs(proj.lateral).max() < 0.3
    assert np.abs(proj.heading_error).max() < 0.2
    obs = world.reset()
    assert obs.state.x == pytest.approx(tiles[0, 2], abs=0.3)
    assert obs.state.y == pytest.approx(tiles[0, 3], abs=0.3)
    assert obs.state.yaw == pytest.approx(tiles[0, 1] + math.pi / 2, abs=0.05)
    assert obs.signals.boundary_distance == pytest.approx(ROAD_WIDTH / 2)


@needs_box2d
@pytest.mark.parametrize("steer", [0.3, -0.3])
def test_positive_steer_turns_left_as_in_our_simulator(world, cfg, steer):
    start = world.reset()
    out = [world.step(steer) for _ in range(5)]
    turned = math.remainder(out[-1].state.yaw - start.state.yaw, 2 * math.pi)
    # our bicycle would turn speed * t * tan(9 deg) / 2.7 = 0.326 rad in 1 s
    assert math.copysign(1.0, turned) == math.copysign(1.0, steer)
    assert 0.25 < abs(turned) < 0.34
    assert math.copysign(1.0, out[-1].projection.lateral) == math.copysign(1.0, steer)
    assert all(abs(o.state.speed - cfg.sim.speed_ms) < 0.15 for o in out)


@needs_box2d
def test_leaving_the_road_is_a_fall_and_the_car_is_put_back(world, cfg):
    world.reset()
    for _ in range(40):
        out = world.step(1.0)  # full lock: off the road within a few seconds
        if out.fall:
            break
    assert out.fall and out.fall_projection.boundary_distance < 0.0
    assert abs(out.fall_projection.lateral) > ROAD_WIDTH / 2
    x, y, heading = world.geometry.point_at(out.projection.s)
    st = out.state  # read back from Box2D after the put-back
    assert math.hypot(st.x - x, st.y - y) < 1e-3
    assert abs(math.remainder(st.yaw - heading, 2 * math.pi)) < 1e-5
    assert st.speed == pytest.approx(cfg.sim.speed_ms, abs=1e-3)
    assert out.projection.lateral == 0.0 and out.signals.heading_error == 0.0
    assert out.projection.s == pytest.approx(out.fall_projection.s)
    hull = world.env.unwrapped.car.hull
    assert abs(hull.angularVelocity) < 1e-9
    # and it drives on: the expert keeps it on the road from there
    after = expert_drive(world, cfg, 25)
    assert not any(o.fall for o in after)
    assert after[-1].projection.s > out.projection.s + 20.0


@needs_box2d
def test_the_lap_join_is_seamless(world, cfg):
    world.reset()
    join = world.loop.start_s  # the lap before the start ends at the start line
    world.put_back(join - 8.0)
    assert world.projection.s == join - 8.0
    assert world.state.speed == pytest.approx(cfg.sim.speed_ms, abs=1e-3)
    out = expert_drive(world, cfg, 15)  # 3 s: about 17 m, across the join
    s = np.array([o.projection.s for o in out])
    assert s[-1] > join + 5.0
    assert np.all(np.diff(s) == pytest.approx(1.111, abs=0.1))  # no jump at the join
    assert not any(o.fall for o in out)
    assert max(abs(o.projection.lateral) for o in out) < 1.0


@needs_box2d
def test_expert_drives_twenty_seconds_without_a_fall(world, cfg):
    obs = world.reset()
    out = expert_drive(world, cfg, 100)
    assert out[-1].step_index == 100 and out[-1].time == pytest.approx(20.0)
    assert not any(o.fall for o in out)
    assert max(abs(o.projection.lateral) for o in out) < 1.5
    speeds = np.array([o.state.speed for o in out])
    assert np.abs(speeds - cfg.sim.speed_ms).max() < 0.15
    # 20 s at 20 km/h along the road (within the speed and cutting of bends)
    assert out[-1].projection.s - obs.projection.s == pytest.approx(111.1, rel=0.05)
    frame = world.render()
    assert frame.shape == (66, 200, 3) and frame.dtype == np.uint8
    assert world.network_input(frame) is frame
    assert world.observation.shape == (96, 96, 3)
    assert world.observation[-6:].mean() < frame[-6:].mean()  # the dark bar is cropped off


@needs_box2d
def test_drive_ends_when_its_time_is_used_and_repeats_exactly(cfg):
    from rgdagger.collect.carracing import CarRacingWorld

    def poses(w):
        w.reset()
        out = [w.step(0.4 * math.sin(k / 3.0)) for k in range(10)]
        assert out[-1].done and out[-1].done_reason == "time"
        with pytest.raises(RuntimeError, match="over"):
            w.step(0.0)
        return np.array([(o.state.x, o.state.y, o.state.yaw) for o in out])

    a, b = CarRacingWorld(11, 2.0, cfg), CarRacingWorld(11, 2.0, cfg)
    try:
        assert np.array_equal(a.track.points, b.track.points)
        first = poses(a)
        assert np.array_equal(first, poses(a))  # reset() replays the episode
        assert np.array_equal(first, poses(b))  # same seed, same drive
    finally:
        a.close()
        b.close()


@needs_box2d
def test_worlds_follow_the_plan_seeds_and_ids(cfg):
    from rgdagger.collect.carracing import carracing_worlds
    from rgdagger.collect.session import iteration_tracks

    plan = iteration_tracks(cfg, 1)
    (w,) = list(carracing_worlds(cfg, plan))
    (again,) = list(carracing_worlds(cfg, plan))
    planned = plan[0][0]
    assert (w.track.track_id, w.track.kind, w.track.seed) == (
        planned.track_id,
        planned.kind,
        planned.seed,
    )
    assert w.duration_s == plan[0][1] and w.track.width == pytest.approx(ROAD_WIDTH)
    assert np.array_equal(w.track.points, again.track.points)


@needs_box2d
def test_an_rg_iteration_on_carracing_writes_a_valid_log(tmp_path, cfg):
    from rgdagger.collect.carracing import carracing_worlds
    from rgdagger.collect.session import DriveJob, run_drive
    from rgdagger.datasets.log import LogReader
    from rgdagger.train.novice import init_novice

    ckpt = init_novice(members=1, seed=0, out=tmp_path / "novice.safetensors")
    out = tmp_path / "rg.mcap"
    summary = run_drive(
        cfg, DriveJob("rg", 1, "train", ckpt), out, progress=False, worlds=carracing_worlds
    )
    reader = LogReader(out)
    steps = reader.steps_frame()
    assert steps.height == summary.steps == 30  # 6 s at 5 Hz
    assert (reader.metadata.algorithm, reader.metadata.iteration) == ("rg", 1)
    assert steps["track_id"].unique().to_list() == [reader.metadata.tracks[0].track_id]
    for col in ("signal_lane", "signal_orient"):
        assert steps[col].is_between(0.0, 1.0).all()
    assert (steps["boundary_distance"] <= ROAD_WIDTH / 2 + 1e-9).all()
    assert steps["novice_mean"].null_count() == 0
    # RG: the expert is queried exactly when it takes control
    assert (steps["expert_queried"] == (steps["controller"] == "expert")).all()
    assert int(steps["fall"].sum()) == summary.falls
    assert np.allclose(steps["speed"], cfg.sim.speed_ms, atol=0.3)
    assert reader.frame(0).shape == (66, 200, 3)  # logged as the novice saw it


@needs_box2d
def test_collect_command_runs_the_base_iteration_on_carracing(tmp_path):
    from rgdagger.collect.__main__ import main as collect_cli
    from rgdagger.datasets.log import LogReader

    out = tmp_path / "base.mcap"
    argv = ["--world", "carracing", "--iteration", "0", "--no-progress",
            "--set", "tracks.base_seconds=4", "--out", str(out)]  # fmt: skip
    assert collect_cli(argv) == 0
    steps = LogReader(out).steps_frame()
    assert steps.height == 20 and (steps["controller"] == "expert").all()
    assert not steps["fall"].any()
