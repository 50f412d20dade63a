"""The live human expert, headless: SDL dummy drivers, scripted events, a fake clock."""

from __future__ import annotations

import os

os.environ["SDL_VIDEODRIVER"] = "dummy"
os.environ["SDL_AUDIODRIVER"] = "dummy"
os.environ["PYGAME_HIDE_SUPPORT_PROMPT"] = "1"

import time
import warnings
from dataclasses import dataclass

import numpy as np
import pygame
import pytest

from rgdagger.collect.human import DriveStopped, LiveSession
from rgdagger.collect.human_input import HumanInput, KeyboardWheel, WheelSettings, gamepad_steer
from rgdagger.collect.human_window import LiveWindowError, beep_samples
from rgdagger.collect.rule_types import NO_INPUTS, Decision, Rule
from rgdagger.collect.rules import check_novice, make_rule
from rgdagger.collect.session import DriveJob, rule_rng, run_drive
from rgdagger.collect.vehicle import VehicleState, bicycle_step
from rgdagger.config import load_config
from rgdagger.datasets.log import LogReader

SHORT = ["tracks.train_tracks=1", "tracks.train_seconds=3"]  # 15 steps at 5 Hz


class FakeClock:
    """Time moves only when the session sleeps: tests never wait."""

    def __init__(self) -> None:
        self.t = 0.0

    def time(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(0.0, seconds)


class ScriptedHuman:
    """An event source: (wall time, event type, attributes) handed out once their time came."""

    def __init__(self, clock: FakeClock, script: list[tuple[float, int, dict]]) -> None:
        self.clock = clock
        self.script = sorted(script, key=lambda row: row[0])
        self.calls = 0

    def __call__(self) -> list[pygame.event.Event]:
        self.calls += 1
        due = []
        while self.script and self.script[0][0] <= self.clock.t:
            _, kind, attrs = self.script.pop(0)
            due.append(pygame.event.Event(kind, **attrs))
        return due


def key(t: float, down: bool, k: int) -> tuple[float, int, dict]:
    return (t, pygame.KEYDOWN if down else pygame.KEYUP, {"key": k})


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides=SHORT)


@pytest.fixture(scope="module")
def novice_ckpt(tmp_path_factory):
    from rgdagger.train.novice import init_novice

    return init_novice(members=1, seed=0, out=tmp_path_factory.mktemp("ckpt") / "n.safetensors")


@pytest.fixture
def sessions():
    """Make sessions; every one is closed after the test (the display is global)."""
    made: list[LiveSession] = []

    def make(cfg, **kw) -> LiveSession:
        kw.setdefault("wait_for_start", False)
        session = LiveSession(cfg, **kw)
        made.append(session)
        return session

    yield make
    for session in made:
        session.close()


def live_drive(cfg, session: LiveSession, job: DriveJob, out, rule_wrapper=None):
    return run_drive(
        cfg,
        job,
        out,
        progress=False,
        expert=session.expert,
        pace=session.pace,
        rule_wrapper=rule_wrapper or session.wrap_rule,
    )


# ------------------------------------------------------------------------------ pure input logic


def test_keyboard_wheel_is_rate_limited_and_self_centring():
    wheel = KeyboardWheel(steer_rate=2.0, return_rate=4.0)
    assert wheel.update(-1, 0.1) == pytest.approx(-0.2)  # RIGHT held: towards -1 at 2/s
    assert wheel.update(-1, 0.3) == pytest.approx(-0.8)
    assert wheel.update(-1, 1.0) == -1.0  # clamped at full lock
    assert wheel.update(0, 0.1) == pytest.approx(-0.6)  # released: back at 4/s
    assert wheel.update(+1, 0.1) == pytest.approx(0.0)  # across the centre at 2 + 4 /s
    assert wheel.update(+1, 0.1) == pytest.approx(0.2)  # then the plain steering rate
    assert wheel.update(0, 1.0) == 0.0  # stops at the centre, no overshoot
    assert wheel.update(+1, 0.0) == 0.0 and wheel.update(+1, -1.0) == 0.0


def test_gamepad_axis_has_a_deadzone_and_stick_right_steers_right():
    assert gamepad_steer(0.05, 0.08) == 0.0 and gamepad_steer(-0.08, 0.08) == 0.0
    assert gamepad_steer(1.0, 0.08) == -1.0 and gamepad_steer(-1.0, 0.08) == 1.0
    assert gamepad_steer(0.54, 0.08) == pytest.approx(-0.5)  # (0.54 - 0.08) / 0.92
    assert gamepad_steer(3.0, 0.0) == -1.0  # out-of-range readings are clipped


def test_sign_convention_positive_steering_turns_left(cfg):
    start = VehicleState(0.0, 0.0, 0.0, cfg.sim.speed_ms)
    assert bicycle_step(start, 1.0, cfg.sim).yaw > 0.0 > bicycle_step(start, -1.0, cfg.sim).yaw
    human = HumanInput(WheelSettings(steer_rate=1.0))
    human.handle(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_RIGHT))
    human.advance(0.25)
    assert human.steer == pytest.approx(-0.25)  # RIGHT: turns right
    human.handle(pygame.event.Event(pygame.KEYUP, key=pygame.K_RIGHT))
    human.handle(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_a))  # A = LEFT
    human.advance(1.0)
    assert human.steer == pytest.approx(1.0)


def test_human_input_events_decision_table():
    human = HumanInput(WheelSettings())
    ev = pygame.event.Event
    assert not human.takeover and human.stop_reason is None
    human.handle(ev(pygame.KEYDOWN, key=pygame.K_SPACE))
    assert human.takeover
    human.handle(ev(pygame.KEYUP, key=pygame.K_SPACE))
    assert not human.takeover
    human.handle(ev(pygame.KEYDOWN, key=pygame.K_t))  # latch on
    human.handle(ev(pygame.KEYUP, key=pygame.K_t))
    assert human.takeover and human.latched
    human.handle(ev(pygame.KEYDOWN, key=pygame.K_t))  # latch off
    assert not human.takeover
    human.handle(ev(pygame.KEYDOWN, key=pygame.K_LEFT))
    human.handle(ev(pygame.KEYDOWN, key=pygame.K_RIGHT))
    assert human.direction == 0  # both held: no pull
    human.handle(ev(pygame.KEYDOWN, key=pygame.K_SPACE))
    human.handle(ev(pygame.WINDOWFOCUSLOST))  # lost focus: nothing stays held
    assert human.direction == 0 and not human.takeover
    # gamepad: the axis takes over steering, an arrow key takes it back
    human.handle(ev(pygame.JOYAXISMOTION, axis=1, value=0.9, instance_id=0))
    assert human.source == "keyboard"  # another axis
    human.handle(ev(pygame.JOYAXISMOTION, axis=0, value=1.0, instance_id=0))
    assert human.source == "gamepad" and human.steer == -1.0
    human.handle(ev(pygame.JOYBUTTONDOWN, button=0, instance_id=0))
    assert human.takeover and human.started
    human.handle(ev(pygame.JOYBUTTONUP, button=0, instance_id=0))
    assert not human.takeover
    human.handle(ev(pygame.JOYBUTTONDOWN, button=3, instance_id=0))
    assert human.latched
    human.handle(ev(pygame.KEYDOWN, key=pygame.K_LEFT))
    assert human.source == "keyboard" and human.steer == 0.0
    human.handle(ev(pygame.QUIT))
    human.handle(ev(pygame.KEYDOWN, key=pygame.K_ESCAPE))
    assert human.stop_reason == "window closed"  # the first reason is kept


def test_beep_is_a_short_int16_tone():
    wave = beep_samples(22050, 2)
    assert wave.dtype == np.int16 and wave.shape[1] == 2 and wave.flags.c_contiguous
    assert 0.15 < len(wave) / 22050 < 0.3
    assert wave[0, 0] == 0 and np.abs(wave).max() > 10000  # faded in, loud enough
    assert np.array_equal(wave[:, 0], wave[:, 1])


def test_wheel_settings_are_validated():
    with pytest.raises(ValueError, match="steer_rate"):
        WheelSettings(steer_rate=0.0)
    with pytest.raises(ValueError, match="deadzone"):
        WheelSettings(deadzone=1.0)


# ------------------------------------------------------------------------------ the session


def test_scripted_human_takes_over_and_the_log_holds_its_actions(
    tmp_path, cfg, novice_ckpt, sessions
):
    clock = FakeClock()
    # pace of step k runs over wall time (0.2 k, 0.2 (k + 1)]; frames every 1/30 s
    script = [
        key(0.05, True, pygame.K_SPACE),  # take over from step 1
        key(0.05, True, pygame.K_RIGHT),  # hold RIGHT for ~1 s
        key(1.05, False, pygame.K_RIGHT),
        key(2.05, False, pygame.K_SPACE),  # hand back from step 11
    ]
    session = sessions(
        cfg,
        clock=clock,
        event_source=ScriptedHuman(clock, script),
        settings=WheelSettings(steer_rate=1.0, return_rate=3.0),
    )
    out = tmp_path / "live.mcap"
    summary = live_drive(cfg, session, DriveJob("rg", 1, "train", novice_ckpt), out)
    steps = LogReader(out).steps_frame()
    assert steps.height == summary.steps == 15
    human = steps.filter(steps["step"].is_between(1, 10))
    assert (human["controller"] == "expert").all() and human["expert_queried"].all()
    assert (human["applied_steer"] == human["expert_steer"]).all()
    # the RIGHT press is seen at the frame t = 1/30 (the press time 0.05 falls inside it), and
    # integrated from then; each step reads the wheel at t = 0.2 k
    held = [-(0.2 * k - 1 / 30) * 1.0 for k in range(1, 6)]
    released = [-0.5, 0.0, 0.0, 0.0, 0.0]  # full lock at 1.033 s, back at 3/s from 1.033 s
    assert human["expert_steer"].to_list() == pytest.approx(held + released, abs=1e-6)
    rise = np.diff(human["expert_steer"].to_numpy()[:5])
    assert np.all(rise < 0) and np.all(np.abs(rise) <= 1.0 * 0.2 + 1e-9)  # smoothly to -1
    # the car turned right while the human steered right (no fall reset in between)
    yaw = np.unwrap(steps["yaw"].to_numpy())
    assert not steps["fall"][1:6].any() and np.all(np.diff(yaw[1:7]) < 0)
    # the rule still decided every step: its seeded draws and inputs are logged throughout
    assert np.allclose(steps["rule_z"].to_numpy(), rule_rng(0, "rg", 1).random(15))
    assert human["rule_p"].null_count() == 0
    assert session.forced_steps == 10 and summary.t_full >= 2.0 - 1e-9
    assert session.falls == int(steps["fall"].sum()) == summary.falls
    assert session.alerts == []  # the key's takeovers are the human's own: no alert
    wall = steps["wall_time"].to_numpy()
    assert np.all(np.isfinite(wall)) and np.all(np.diff(wall) >= 0) and wall[0] > 1e9
    assert clock.t == pytest.approx(15 * 0.2)  # the drive took 3 s of (fake) real time


@dataclass
class HandOver(Rule):
    """Test rule: the expert drives at the given steps (counted by calls), else the novice."""

    steps: tuple[int, ...]
    name = "handover"
    calls: int = 0

    def decide(self, ctx, query_expert, rng):
        step, self.calls = self.calls, self.calls + 1
        if step in self.steps:
            return Decision(True, True, float(query_expert()), NO_INPUTS)
        return Decision(False, False, None, NO_INPUTS)

    def decide_arrays(self, steps, expert, z, starts):
        raise NotImplementedError("counts calls: no vectorised twin")


@pytest.mark.parametrize("audio", ["dummy", "broken"])
def test_rule_takeover_flashes_and_beeps(tmp_path, cfg, novice_ckpt, sessions, monkeypatch, audio):
    if audio == "broken":

        def no_mixer(*args, **kwargs):
            raise pygame.error("no audio device")

        monkeypatch.setattr(pygame.mixer, "init", no_mixer)
        monkeypatch.setattr(pygame.mixer, "get_init", lambda: None)
    clock = FakeClock()
    samples: list[tuple[float, tuple[int, int, int]]] = []

    def watcher():  # samples the window's border each frame (what the last draw showed)
        surface = pygame.display.get_surface()
        samples.append((clock.t, tuple(surface.get_at((3, 3)))[:3]))
        return []

    session = sessions(cfg, clock=clock, event_source=watcher)
    assert session.audio == (audio == "dummy")
    if audio == "broken":
        assert "no audio device" in session.audio_error
    rule = HandOver(steps=(4, 5, 6, 9, 10))
    out = tmp_path / "alert.mcap"
    live_drive(cfg, session, DriveJob("rg", 1, "train", novice_ckpt), out,
               rule_wrapper=lambda _: session.wrap_rule(rule))  # fmt: skip
    assert session.alerts == [4, 9]  # each hand-over to the human, once
    assert session.beeps == (2 if audio == "dummy" else 0)
    steps = LogReader(out).steps_frame()
    assert steps.filter(steps["takeover"])["step"].to_list() == [4, 9]
    # the border flashes red/yellow after the hand-over at step 4 (wall 0.8 s), not before,
    # and stops when the novice drives again at step 7 (1.4 s), although the alert's 1.5 s
    # have not passed (before: it flashed on over the novice's steps until 2.3 s)
    alert = {(230, 30, 30), (250, 210, 0)}
    before = {c for t, c in samples if t < 0.8}
    during = {c for t, c in samples if 0.85 < t < 1.35}
    novice = {c for t, c in samples if 1.5 < t < 1.75}
    again = {c for t, c in samples if 1.85 < t < 2.15}  # the hand-over at step 9 (1.8 s)
    after = {c for t, c in samples if 2.3 < t < 2.9}  # the novice again from step 11 (2.2 s)
    assert not before & alert and during == alert
    assert not novice & alert and again == alert and not after & alert
    assert not session.window.alerting(clock.t)


def test_escape_stops_the_drive_and_leaves_a_readable_partial(tmp_path, cfg, novice_ckpt, sessions):
    clock = FakeClock()
    session = sessions(
        cfg, clock=clock, event_source=ScriptedHuman(clock, [key(0.5, True, pygame.K_ESCAPE)])
    )
    out = tmp_path / "stopped.mcap"
    with pytest.raises(DriveStopped, match=r"stopped by the human \(Escape pressed\) after 3"):
        live_drive(cfg, session, DriveJob("rg", 1, "train", novice_ckpt), out)
    partial = out.with_name(out.name + ".partial")
    assert not out.exists() and partial.exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        steps = LogReader(partial).steps_frame()
    assert steps.height == 3  # steps 0-2 were driven before the key at 0.5 s


def test_posted_window_events_reach_the_session(cfg, sessions):
    """The default event source is pygame's own queue: posted keys steer, QUIT stops."""
    clock = FakeClock()
    session = sessions(cfg, clock=clock, settings=WheelSettings(steer_rate=2.0))
    pygame.event.clear()
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_LEFT))
    session.pace(0.0)
    assert session.input.steer == pytest.approx(0.4, abs=1e-6)  # 0.2 s at 2/s, turning left
    pygame.event.post(pygame.event.Event(pygame.QUIT))
    with pytest.raises(DriveStopped, match="window closed"):
        session.pace(0.2)


def test_start_screen_waits_for_enter(cfg, sessions):
    from rgdagger.collect.tracks import make_track

    clock = FakeClock()
    human = ScriptedHuman(clock, [key(0.3, True, pygame.K_RETURN)])
    session = sessions(cfg, clock=clock, event_source=human, wait_for_start=True)
    track = make_track("train", 0, 3.0, cfg.sim, cfg.tracks, cfg.seed)
    session.expert.reset(track, np.random.default_rng(0))
    assert session.input.started and 0.3 <= clock.t < 0.4 and human.calls >= 9


def test_pacing_holds_the_slot_and_reanchors_after_a_stall(cfg, sessions):
    clock = FakeClock()
    session = sessions(cfg, clock=clock, event_source=lambda: [])
    session.pace(0.0)
    assert clock.t == pytest.approx(0.2)
    clock.t += 0.05  # the step itself took 50 ms: the slot absorbs it
    session.pace(0.2)
    assert clock.t == pytest.approx(0.4) and session.late_steps == 0
    clock.t += 1.0  # a one-second stall
    session.pace(0.4)
    assert clock.t == pytest.approx(1.4) and session.late_steps == 1  # no wait, re-anchored
    session.pace(0.6)
    assert clock.t == pytest.approx(1.6)  # a full slot again, no burst of catch-up steps


def test_real_pacing_runs_at_control_rate(cfg, sessions):
    session = sessions(cfg, event_source=lambda: [])
    ticks = [time.perf_counter()]
    for k in range(5):
        session.pace(k * cfg.sim.dt)
        ticks.append(time.perf_counter())
    gaps = np.diff(ticks)
    assert abs(ticks[-1] - ticks[0] - 5 * 0.2) < 0.06, gaps
    assert np.all(np.abs(gaps - 0.2) < 0.06), gaps


def test_wrapper_keeps_the_rule_contract(cfg, sessions):
    session = sessions(cfg, event_source=lambda: [])
    rule = session.wrap_rule(make_rule("ensemble", cfg.rules))
    assert rule.name == "ensemble" and rule.needs_novice_variance
    assert rule.label_steps == "expert_controlled"
    with pytest.raises(Exception, match="needs a variance"):
        check_novice(rule, has_novice=True, has_variance=False, has_p_unsafe=False)


def test_no_display_is_a_clear_error(cfg, monkeypatch):
    def no_video(*args, **kwargs):
        raise pygame.error("No available video device")

    monkeypatch.setattr(pygame.display, "set_mode", no_video)
    with pytest.raises(LiveWindowError, match="needs a display"):
        LiveSession(cfg)


def test_a_missing_gamepad_is_a_clear_error_and_closes_the_window(cfg):
    with pytest.raises(LiveWindowError, match="gamepad 3 not found"):
        LiveSession(cfg, joystick=3, wait_for_start=False)
    assert not pygame.display.get_init()


# ------------------------------------------------------------------ unattended: autostart, SIGTERM


def test_autostart_is_a_config_key_and_does_not_wait_for_enter(cfg, sessions):
    from rgdagger.collect.tracks import make_track

    auto = load_config(overrides=[*SHORT, "expert.live_autostart=true"])
    clock = FakeClock()
    session = LiveSession(auto, clock=clock, event_source=lambda: [])  # no ENTER ever comes
    try:
        assert not session.wait_for_start
        track = make_track("train", 0, 3.0, auto.sim, auto.tracks, auto.seed)
        session.expert.reset(track, np.random.default_rng(0))  # returns: no wait
        assert clock.t == 0.0
    finally:
        session.close()
    waits = LiveSession(cfg, clock=FakeClock(), event_source=lambda: [])
    try:
        assert waits.wait_for_start  # the default still waits for the person
    finally:
        waits.close()


def _collect(out, *extra, base_seconds=2.0):
    """rgdagger-collect --expert live in a subprocess, headless (SDL's dummy drivers)."""
    import subprocess
    import sys

    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"}
    argv = [sys.executable, "-m", "rgdagger.collect", "--iteration", "0", "--expert", "live",
            "--set", f"tracks.base_seconds={base_seconds}", "--no-progress", "--out", str(out),
            *extra]  # fmt: skip
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)  # fmt: skip


def test_autostart_drives_headless_through_the_command(tmp_path):
    # before: SDL_VIDEODRIVER=dummy waited for ENTER for ever
    out = tmp_path / "auto.mcap"
    proc = _collect(out, "--autostart")
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert out.exists() and "10 steps" in stdout  # 2 s at 5 Hz, in real time
    assert LogReader(out).steps_frame().height == 10


def test_sigterm_is_reported_as_a_termination_with_the_partial(tmp_path):
    import signal

    out = tmp_path / "live.mcap"
    partial = out.with_name(out.name + ".partial")
    proc = _collect(out, "--autostart", base_seconds=120.0)
    try:
        deadline = time.monotonic() + 60
        while not (partial.exists() and partial.stat().st_size > 20_000):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    # before: "live drive stopped by the human (window closed) after N step(s)" (SDL turned
    # the signal into a window-close event), without the file's name
    assert proc.returncode == 2
    assert "stopped by the human" not in stderr
    line = stderr.strip().splitlines()[-1]
    assert line.startswith("error: live drive terminated by SIGTERM after ")
    assert line.endswith(
        f"step(s) (not by the human); the steps driven so far are in {partial} "
        f"(`rgdagger-datasets recover {partial}` makes it a complete log)"
    )
    assert not out.exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert LogReader(partial).steps_frame().height >= 1
