"""A live human expert: a pygame-ce window, keyboard or gamepad steering, real-time pacing.

The thesis drove with a human at a joystick (section 3.1). :class:`LiveSession` plugs a person
into the ordinary collection loop through its three hooks (``rgdagger-collect --expert live``):

- ``session.expert``: an :class:`~rgdagger.collect.experts.Expert` whose ``act`` returns the
  human's steering now (the virtual wheel or the gamepad axis).
- ``session.pace``: called once per step after the step; sleeps so that steps run at
  ``sim.control_hz`` in real time, and meanwhile pumps the window's events, integrates the
  wheel and redraws (about 30 frames a second).
- ``session.wrap_rule``: wraps the decision rule. While the take-over key is held (or latched)
  the human drives, HG-DAgger style, whatever the rule says; the rule still decides every step
  (its draws and inputs are logged as usual). When the rule itself hands control to the human,
  the window flashes "TAKE OVER" and a short beep sounds (and ``session.on_alert``, when set,
  gets the step: ``--rerun`` shows it as an event).

Sign convention: steering > 0 turns left (``rgdagger.collect.human_input``, the wheel and the
gamepad axis).

Keys: LEFT/RIGHT (or A/D) steer; SPACE held = take over; T toggles a latched take-over; ESC or
closing the window stops the drive (:class:`DriveStopped`; the log stays a readable
``.partial``). Gamepad: axis 0 steers, button 0 (A / cross) held = take over, button 3
(Y / triangle) toggles it.

What the window shows: the loop gives the session no frame, so the session renders the driver
view itself with the config's camera. Each step it shows the state the *next* step will see:
the pose after the applied steering (predicted with the same bicycle model and fall reset as
the built-in simulator), so the human reacts to what comes, not to the step just gone. To see
every step the wrapper asks the expert (the human: a free read of the wheel) every step; the
logged ``expert_queried`` stays the rule's own, so t_limited is unchanged.

The pieces: the inputs (``human_input``: wheel, gamepad axis, keys), the window
(``human_window``: display, gamepad, sound, drawing), the rule wrapper (``human_override``);
this module is the session that joins them to the loop.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any, Protocol

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
# SDL turns SIGINT and SIGTERM into a window-close event: a SIGTERM then read as "stopped by
# the human (window closed)". Python keeps both signals (LiveSession handles SIGTERM).
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")
import pygame

from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import ExpertView
from rgdagger.collect.human_input import HumanInput, WheelSettings
from rgdagger.collect.human_override import HumanOverride
from rgdagger.collect.human_window import LiveWindow
from rgdagger.collect.rule_types import Decision, Rule, RuleContext
from rgdagger.collect.vehicle import VehicleState, bicycle_step
from rgdagger.config import Config
from rgdagger.datasets.track import Track
from rgdagger.errors import RgDaggerError

__all__ = [
    "Clock",
    "DriveStopped",
    "DriveTerminated",
    "EventSource",
    "LiveExpert",
    "LiveSession",
    "RealClock",
]


class DriveStopped(RgDaggerError):
    """The human ended the live drive (Escape or the window closed).

    Raised out of the collection loop like a Ctrl-C: the collection aborts its log writer, so
    everything driven so far stays in ``OUT.partial``, readable with ``LogReader``.
    """


class DriveTerminated(RgDaggerError):
    """The live drive was ended by a signal (SIGTERM), not by the human.

    Raised out of the collection loop like :class:`DriveStopped`: the steps driven so far
    stay in ``OUT.partial`` (``rgdagger-datasets recover`` makes it a complete log)."""


class Clock(Protocol):
    """Wall clock and sleep of the pacing (injected in tests so they never wait)."""

    def time(self) -> float:
        """Seconds, monotonic."""
        ...

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds``."""
        ...


class RealClock:
    """``time.perf_counter`` and ``time.sleep``."""

    def time(self) -> float:
        return time.perf_counter()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


EventSource = Callable[[], Iterable[Any]]
"""Returns the window events since the last call (default ``pygame.event.get``)."""


class LiveExpert:
    """The human as an :class:`~rgdagger.collect.experts.Expert`: ``act`` reads the wheel."""

    def __init__(self, session: LiveSession) -> None:
        self._session = session

    def reset(self, track: Track, rng: np.random.Generator) -> None:
        """A new track: centre the wheel, show its start (and wait for ENTER on the first)."""
        self._session._on_track(track)

    def act(self, view: ExpertView, in_control: bool) -> float:
        """The human's steering now (keeps ``view`` for the window)."""
        self._session._on_view(view)
        return self._session.input.steer


class LiveSession:
    """A human driving through a pygame-ce window; the collection loop's expert/pace/rule hooks.

    ``joystick``: index of the gamepad to use; None takes the first one connected, if any
    (without one, the keyboard). ``clock`` paces and times the window (inject a fake one in
    tests); ``event_source`` replaces ``pygame.event.get`` (scripted events in tests).
    ``wait_for_start``: before the first step, show the road and wait for ENTER (or a gamepad
    button); None (the default) waits unless the config's ``expert.live_autostart`` is set.
    While the session is open a SIGTERM raises :class:`DriveTerminated` out of the loop (in
    the main thread; the previous handler comes back on ``close``).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        window_size: tuple[int, int] = (800, 400),
        joystick: int | None = None,
        clock: Clock | None = None,
        event_source: EventSource | None = None,
        settings: WheelSettings | None = None,
        wait_for_start: bool | None = None,
    ) -> None:
        self.cfg = cfg
        self.dt = cfg.sim.dt
        self.settings = settings or WheelSettings()
        self.clock: Clock = clock or RealClock()
        self.input = HumanInput(self.settings)
        self.wait_for_start = (
            not cfg.expert.live_autostart if wait_for_start is None else wait_for_start
        )
        self._events: EventSource = event_source or pygame.event.get
        camera = Camera(cfg.camera)
        self.expert = LiveExpert(self)
        """The Expert to pass to the collection (``run_drive(expert=...)``)."""

        # what the window shows and the session counted
        self.step = 0
        """Steps decided so far (the log's global step of the next one)."""
        self.track_index = -1
        self.falls = 0
        """Falls so far (predicted from the applied steering, as the simulator does)."""
        self.alerts: list[int] = []
        """Steps at which the rule handed control to the human (the takeover alert fired)."""
        self.on_alert: Callable[[int], None] | None = None
        """Called with the step of each TAKE OVER alert (a live Rerun view shows it)."""
        self.beeps = 0
        """Alert beeps actually played (0 without an audio device)."""
        self.forced_steps = 0
        """Steps the human drove by the take-over key."""
        self.late_steps = 0
        """Steps that overran their real-time slot (the pacing re-anchored)."""
        self.controller = "novice"
        """Who drives now: 'human (key)', 'human (rule)' or 'novice'."""
        self.last_decision: Decision | None = None
        self.last_ctx: RuleContext | None = None
        self.applied: float | None = None
        """Steering applied at the last step (by whoever drove)."""
        self._track: Track | None = None
        self._view: ExpertView | None = None
        self._prev_by_rule = False
        self._last_beep = -math.inf
        self._wall0: float | None = None
        self._sim0 = 0.0
        self._last_input = self.clock.time()

        self.window = LiveWindow(camera, window_size, joystick)
        """The window, its gamepad and its alert sound."""
        if self.window.joystick is not None:
            self.input.source = "gamepad"
        self._old_sigterm: Any = None
        if threading.current_thread() is threading.main_thread():
            self._old_sigterm = signal.signal(signal.SIGTERM, self._on_sigterm)

    def _on_sigterm(self, signum: int, frame: object) -> None:
        raise DriveTerminated(
            f"live drive terminated by SIGTERM after {self.step} step(s) (not by the human)"
        )

    @property
    def audio(self) -> bool:
        """Whether the alert can beep."""
        return self.window.audio

    @property
    def audio_error(self) -> str | None:
        """Why the alert has no sound (no audio device), else None."""
        return self.window.audio_error

    @property
    def gamepad(self) -> str | None:
        """The opened gamepad's name, or None."""
        return self.window.gamepad

    # ------------------------------------------------------------------ loop hooks

    def wrap_rule(self, rule: Rule) -> Rule:
        """The collection's ``rule_wrapper``: ``rule`` plus the human's take-over key."""
        return HumanOverride(rule, self.input, self._on_decision)

    def pace(self, sim_time: float) -> None:
        """Hold the step's real-time slot: wait until ``dt`` after the previous step's slot.

        Meanwhile pump the window's events, move the wheel and redraw. A step that overran its
        slot by more than a period re-anchors the schedule (no burst of fast steps after a
        stall). Raises :class:`DriveStopped` when the human pressed Escape or closed the window.
        """
        now = self.clock.time()
        if self._wall0 is None:
            self._wall0, self._sim0 = now, sim_time
        target = self._wall0 + (sim_time - self._sim0) + self.dt
        if now > target + self.dt:
            self.late_steps += 1
            self._wall0 = now - (sim_time - self._sim0) - self.dt
            target = now
        period = 1.0 / self.settings.fps
        while True:
            self._tick(now)
            now = self.clock.time()
            remaining = target - now
            if remaining <= 0.0:
                break
            self.clock.sleep(min(remaining, period))
            now = self.clock.time()

    def close(self) -> None:
        """Close the window, the gamepad and the audio, and give SIGTERM back (idempotent)."""
        if self._old_sigterm is not None:
            signal.signal(signal.SIGTERM, self._old_sigterm)
            self._old_sigterm = None
        self.window.close()

    def __enter__(self) -> LiveSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ called by the expert/rule

    def _on_track(self, track: Track) -> None:
        self._track = track
        self.track_index += 1
        self.input.wheel.centre()
        self._prev_by_rule = False
        x, y = (float(v) for v in track.points[0])
        self.window.show(track, x, y, float(track.heading[0]), 0)
        if self.wait_for_start and self.track_index == 0:
            self._wait_for_start()

    def _on_view(self, view: ExpertView) -> None:
        self._view = view

    def _on_decision(
        self, ctx: RuleContext, inner: Decision, decision: Decision, forced: bool
    ) -> None:
        by_rule = inner.expert_controls and not forced
        if by_rule and not self._prev_by_rule:
            self.alerts.append(self.step)
            self._alert()
            if self.on_alert is not None:
                self.on_alert(self.step)
        elif not by_rule and self._prev_by_rule:
            self.window.flash(-math.inf)  # the rule gave control back: TAKE OVER is over
        self._prev_by_rule = by_rule
        self.forced_steps += forced
        self.controller = "human (key)" if forced else "human (rule)" if by_rule else "novice"
        self.last_decision, self.last_ctx = decision, ctx
        if decision.expert_controls:
            assert decision.expert_steer is not None  # Decision: control implies a query
            applied = float(decision.expert_steer)
        else:
            applied = float(ctx.novice_mean) if ctx.novice_mean is not None else 0.0
        self.applied = max(-1.0, min(1.0, applied))
        self._predict(self.applied)
        self.step += 1

    def _predict(self, applied: float) -> None:
        """Show the pose the next step will see (the simulator's bicycle step and fall reset)."""
        view = self._view
        if view is None:
            return
        state = bicycle_step(view.state, applied, self.cfg.sim)
        proj = view.geometry.project(state.x, state.y, view.projection.index, state.yaw)
        if proj.boundary_distance < 0.0:
            self.falls += 1
            x, y, heading = view.geometry.point_at(proj.s)
            state = VehicleState(x, y, heading, state.speed)
        self.window.show(self._track, state.x, state.y, state.yaw, proj.index)

    def _alert(self) -> None:
        now = self.clock.time()
        self.window.flash(now + self.settings.alert_s)
        if self.window.audio and now - self._last_beep >= self.settings.beep_gap_s:
            self.beeps += self.window.beep()
            self._last_beep = now

    # ------------------------------------------------------------------ events and redraws

    def _pump(self, now: float) -> None:
        for event in self._events():
            self.input.handle(event)
        if self._events is not pygame.event.get:
            pygame.event.pump()
        self.input.advance(min(max(now - self._last_input, 0.0), 0.5))
        self._last_input = now
        if self.input.stop_reason is not None:
            raise DriveStopped(
                f"live drive stopped by the human ({self.input.stop_reason}) after "
                f"{self.step} step(s)"
            )

    def _tick(self, now: float) -> None:
        self._pump(now)
        self.window.draw(now, self)

    def _wait_for_start(self) -> None:
        period = 1.0 / self.settings.fps
        while not self.input.started:
            self._tick(self.clock.time())
            self.clock.sleep(period)
        self.input.wheel.centre()
