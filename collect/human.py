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
  the window flashes "TAKE OVER" and a short beep sounds.

Sign convention: steering > 0 turns left (the simulator's yaw grows counter-clockwise, see
``rgdagger.collect.vehicle``). LEFT moves the wheel towards +1, RIGHT towards -1; a gamepad
stick pushed right (axis > 0) steers right (steering < 0).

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
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame

from rgdagger.algorithms import Algorithm, LabelSteps, NoviceVariant
from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import ExpertView
from rgdagger.collect.rule_types import Decision, Rule, RuleContext, UniformSource
from rgdagger.collect.vehicle import VehicleState, bicycle_step
from rgdagger.config import Config
from rgdagger.datasets.track import Track
from rgdagger.errors import RgDaggerError

__all__ = [
    "Clock",
    "DriveStopped",
    "EventSource",
    "HumanInput",
    "HumanOverride",
    "KeyboardWheel",
    "LiveExpert",
    "LiveSession",
    "LiveWindowError",
    "RealClock",
    "WheelSettings",
    "beep_samples",
    "gamepad_steer",
]


class DriveStopped(RgDaggerError):
    """The human ended the live drive (Escape or the window closed).

    Raised out of the collection loop like a Ctrl-C: the collection aborts its log writer, so
    everything driven so far stays in ``OUT.partial``, readable with ``LogReader``.
    """


class LiveWindowError(RgDaggerError):
    """The live window could not be opened (no display, no video driver)."""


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


@dataclass(frozen=True)
class WheelSettings:
    """How the human's inputs become steering, and how the window behaves."""

    steer_rate: float = 2.0
    """Keyboard wheel: steering units per second towards full lock while an arrow is held
    (2.0: full lock in 0.5 s)."""
    return_rate: float = 3.0
    """Keyboard wheel: units per second back to the centre once the arrows are released."""
    deadzone: float = 0.08
    """Gamepad: |axis| below this reads as centred; the rest is rescaled to [0, 1]."""
    axis: int = 0
    """Gamepad axis that steers (0: the left stick's x on most pads)."""
    takeover_buttons: tuple[int, ...] = (0,)
    """Gamepad buttons that take over while held (0: A / cross)."""
    toggle_buttons: tuple[int, ...] = (3,)
    """Gamepad buttons that toggle a latched take-over (3: Y / triangle)."""
    fps: float = 30.0
    """Window redraws (and input samples) per second while pacing."""
    alert_s: float = 1.5
    """How long the TAKE OVER banner flashes after the rule hands control over."""
    beep_gap_s: float = 0.6
    """At most one beep in this many seconds (RG-DAgger may hand over at consecutive steps)."""

    def __post_init__(self) -> None:
        for name in ("steer_rate", "return_rate", "fps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"WheelSettings.{name} must be positive, got {value!r}")
        if not 0.0 <= self.deadzone < 1.0:
            raise ValueError(f"WheelSettings.deadzone must be in [0, 1), got {self.deadzone!r}")


# ------------------------------------------------------------------------------ pure input logic


class KeyboardWheel:
    """A virtual steering wheel for arrow keys: rate-limited towards full lock, self-centring.

    ``update(direction, dt)`` with direction +1 (LEFT held), -1 (RIGHT held) or 0 moves the
    position towards ``direction`` by at most ``rate * dt``: ``steer_rate`` while a key is held
    (``steer_rate + return_rate`` when swinging across the centre), ``return_rate`` back to 0.
    """

    def __init__(self, steer_rate: float = 2.0, return_rate: float = 3.0) -> None:
        self.steer_rate = float(steer_rate)
        self.return_rate = float(return_rate)
        self.position = 0.0

    def update(self, direction: int, dt: float) -> float:
        """Advance by ``dt`` seconds with ``direction`` held; the new position in [-1, 1]."""
        if dt <= 0.0:
            return self.position
        target = float(max(-1, min(1, direction)))
        if target == 0.0:
            rate = self.return_rate
        elif self.position * target < 0.0:
            rate = self.steer_rate + self.return_rate
        else:
            rate = self.steer_rate
        delta = target - self.position
        limit = rate * dt
        self.position += max(-limit, min(limit, delta))
        return self.position

    def centre(self) -> None:
        """Straight ahead (a new track)."""
        self.position = 0.0


def gamepad_steer(axis_value: float, deadzone: float = 0.08) -> float:
    """Steering from a stick axis in [-1, 1]: pushed right (> 0) steers right (< 0).

    |axis| below ``deadzone`` is centred; beyond it the travel is rescaled so that full
    deflection is full lock.
    """
    value = max(-1.0, min(1.0, float(axis_value)))
    magnitude = abs(value)
    if magnitude <= deadzone:
        return 0.0
    scaled = (magnitude - deadzone) / (1.0 - deadzone)
    return -math.copysign(min(1.0, scaled), value)


_LEFT_KEYS = frozenset({pygame.K_LEFT, pygame.K_a})
_RIGHT_KEYS = frozenset({pygame.K_RIGHT, pygame.K_d})
_TAKEOVER_KEYS = frozenset({pygame.K_SPACE})
_TOGGLE_KEYS = frozenset({pygame.K_t})
_START_KEYS = frozenset({pygame.K_RETURN, pygame.K_KP_ENTER})


class HumanInput:
    """The human's inputs from window events: wheel, take-over key, stop request.

    Fed with pygame events (``handle``) and advanced in time (``advance``); pure otherwise, so
    tests drive it with constructed events. The steering source is whichever was used last:
    an arrow key switches to the keyboard wheel, a gamepad axis moved past the dead zone
    switches to the gamepad.
    """

    def __init__(self, settings: WheelSettings) -> None:
        self.settings = settings
        self.wheel = KeyboardWheel(settings.steer_rate, settings.return_rate)
        self._left = self._right = False
        self._held_keys: set[int] = set()
        self._held_buttons: set[int] = set()
        self.latched = False
        """Take-over toggled on (T or the toggle button)."""
        self.axis_value = 0.0
        """Last reading of the steering axis."""
        self.source = "keyboard"
        """'keyboard' or 'gamepad': where the steering comes from now."""
        self.stop_reason: str | None = None
        """Why the human asked to stop ('Escape pressed', 'window closed'), else None."""
        self.started = False
        """ENTER or a gamepad button was pressed (the start screen)."""

    @property
    def direction(self) -> int:
        """+1 while only LEFT is held, -1 while only RIGHT is held, else 0."""
        return int(self._left) - int(self._right)

    @property
    def takeover(self) -> bool:
        """The human wants to drive: the take-over key or button held, or the latch on."""
        return bool(self._held_keys or self._held_buttons) or self.latched

    @property
    def steer(self) -> float:
        """The human's steering now, in [-1, 1] (> 0 turns left)."""
        if self.source == "gamepad":
            return gamepad_steer(self.axis_value, self.settings.deadzone)
        return max(-1.0, min(1.0, self.wheel.position))

    def handle(self, event: Any) -> None:
        """Apply one pygame event."""
        kind = event.type
        if kind == pygame.QUIT:
            self.stop_reason = self.stop_reason or "window closed"
        elif kind == pygame.KEYDOWN:
            self._key(event.key, True)
        elif kind == pygame.KEYUP:
            self._key(event.key, False)
        elif kind == pygame.JOYAXISMOTION:
            if event.axis == self.settings.axis:
                self.axis_value = float(event.value)
                if abs(self.axis_value) > self.settings.deadzone:
                    self.source = "gamepad"
        elif kind == pygame.JOYBUTTONDOWN:
            self.started = True
            if event.button in self.settings.takeover_buttons:
                self._held_buttons.add(event.button)
            if event.button in self.settings.toggle_buttons:
                self.latched = not self.latched
        elif kind == pygame.JOYBUTTONUP:
            self._held_buttons.discard(event.button)
        elif kind == pygame.WINDOWFOCUSLOST:
            # keys released outside the window never send KEYUP: let go of everything held
            self._left = self._right = False
            self._held_keys.clear()

    def _key(self, key: int, down: bool) -> None:
        if key == pygame.K_ESCAPE and down:
            self.stop_reason = self.stop_reason or "Escape pressed"
        elif key in _LEFT_KEYS:
            self._left = down
            self.source = "keyboard" if down else self.source
        elif key in _RIGHT_KEYS:
            self._right = down
            self.source = "keyboard" if down else self.source
        elif key in _TAKEOVER_KEYS:
            if down:
                self._held_keys.add(key)
            else:
                self._held_keys.discard(key)
        elif key in _TOGGLE_KEYS and down:
            self.latched = not self.latched
        elif key in _START_KEYS and down:
            self.started = True

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass with the keys as they are (moves the keyboard wheel)."""
        self.wheel.update(self.direction, dt)


def beep_samples(rate: int, channels: int, *, freq: float = 880.0, seconds: float = 0.09):
    """A "beep-beep" alert: two sine pulses with short fades, int16 of shape (n, channels)."""
    n = max(1, int(rate * seconds))
    t = np.arange(n) / rate
    pulse = np.sin(2.0 * np.pi * freq * t)
    fade = max(1, min(n // 2, int(rate * 0.008)))
    ramp = np.linspace(0.0, 1.0, fade)
    pulse[:fade] *= ramp
    pulse[-fade:] *= ramp[::-1]
    gap = np.zeros(max(1, int(rate * 0.05)))
    wave = np.concatenate([pulse, gap, pulse * 0.9]) * 0.6
    mono = (wave * 32767).astype(np.int16)
    return np.ascontiguousarray(np.repeat(mono[:, None], channels, axis=1))


# --------------------------------------------------------------------------------- the session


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


V = TypeVar("V")


class _FromWrapped(Generic[V]):
    """A rule attribute (class-level on :class:`Rule`) that :class:`HumanOverride` reads from
    the rule it wraps."""

    def __set_name__(self, owner: type, attr: str) -> None:
        self.attr = attr

    def __get__(self, obj: HumanOverride | None, owner: type | None = None) -> V:
        if obj is None:
            raise AttributeError(f"{self.attr}: read from the rule a HumanOverride wraps")
        return getattr(obj.rule, self.attr)


class HumanOverride(Rule):
    """A rule wrapped with the human's take-over key (HG-DAgger style).

    While the key is held or latched: ``Decision(True, True, human steer, inputs of the wrapped
    rule)``; otherwise the wrapped rule's decision. The wrapped rule decides every step either
    way, so its draws and logged inputs are those of a drive without a human.
    """

    spec = _FromWrapped[Algorithm]()
    name = _FromWrapped[str]()
    title = _FromWrapped[str]()
    variant = _FromWrapped[NoviceVariant]()
    label_steps = _FromWrapped[LabelSteps]()
    needs_novice = _FromWrapped[bool]()
    needs_novice_variance = _FromWrapped[bool]()
    needs_novice_p_unsafe = _FromWrapped[bool]()
    draws_per_step = _FromWrapped[int]()

    def __init__(self, rule: Rule, session: LiveSession) -> None:
        self.rule = rule
        self._session = session

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """The wrapped rule's decision, overridden while the human holds the take-over key."""
        inner = self.rule.decide(ctx, query_expert, rng)
        human = float(query_expert())  # the human watches every step; the loop caches it
        forced = self._session.input.takeover
        decision = Decision(True, True, human, inner.inputs) if forced else inner
        self._session._on_decision(ctx, inner, decision, forced)
        return decision

    def decide_arrays(self, steps, expert, z, starts):
        raise NotImplementedError(
            "a human's take-over key is not in the log's inputs: re-score the wrapped rule"
        )

    def __repr__(self) -> str:
        return f"HumanOverride({self.rule!r})"


_COLOURS = {
    "bg": (24, 24, 28),
    "text": (230, 230, 230),
    "dim": (150, 150, 160),
    "human": (70, 200, 90),
    "novice": (90, 160, 240),
    "alert_a": (230, 30, 30),
    "alert_b": (250, 210, 0),
    "gauge": (80, 80, 90),
}


class LiveSession:
    """A human driving through a pygame-ce window; the collection loop's expert/pace/rule hooks.

    ``joystick``: index of the gamepad to use; None takes the first one connected, if any
    (without one, the keyboard). ``clock`` paces and times the window (inject a fake one in
    tests); ``event_source`` replaces ``pygame.event.get`` (scripted events in tests).
    ``wait_for_start``: before the first step, show the road and wait for ENTER (or a gamepad
    button).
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
        wait_for_start: bool = True,
    ) -> None:
        self.cfg = cfg
        self.dt = cfg.sim.dt
        self.settings = settings or WheelSettings()
        self.clock: Clock = clock or RealClock()
        self.input = HumanInput(self.settings)
        self.wait_for_start = wait_for_start
        self._events: EventSource = event_source or pygame.event.get
        self._camera = Camera(cfg.camera)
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
        self._shown: tuple[float, float, float, int | None] | None = None
        self._frame_surface: Any = None
        self._frame_dirty = False
        self._prev_by_rule = False
        self._alert_until = -math.inf
        self._last_beep = -math.inf
        self._wall0: float | None = None
        self._sim0 = 0.0
        self._last_input = self.clock.time()
        self._closed = False

        self._joystick: Any = None
        self._open_window(window_size)
        try:
            self._joystick = self._open_joystick(joystick)
            self._beep = self._open_audio()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ pygame setup

    def _open_window(self, size: tuple[int, int]) -> None:
        w, h = int(size[0]), int(size[1])
        if w < 200 or h < 160:
            raise ValueError(f"window_size must be at least (200, 160), got {size!r}")
        try:
            pygame.display.init()
            self._screen = pygame.display.set_mode((w, h))
        except pygame.error as exc:
            pygame.display.quit()
            raise LiveWindowError(
                f"cannot open the live window ({exc}); a live human needs a display "
                f"(set DISPLAY, or SDL_VIDEODRIVER=dummy for a headless test)"
            ) from None
        pygame.display.set_caption("rgdagger: live expert")
        pygame.font.init()
        self._font = pygame.font.Font(None, 22)
        self._big_font = pygame.font.Font(None, 64)
        self._bar_h = 78
        self._frame_rect = pygame.Rect(0, 0, w, h - self._bar_h)

    def _open_joystick(self, index: int | None) -> Any:
        pygame.joystick.init()
        count = pygame.joystick.get_count()
        if index is None:
            if count == 0:
                return None
            index = 0
        if not 0 <= index < count:
            raise LiveWindowError(
                f"gamepad {index} not found ({count} connected); leave --joystick out for "
                f"the keyboard"
            )
        pad = pygame.joystick.Joystick(index)
        pad.init()
        self.input.source = "gamepad"
        return pad

    def _open_audio(self) -> Any:
        """The alert sound, or None (no audio device: the alert is visual only)."""
        self.audio_error: str | None = None
        try:
            if pygame.mixer.get_init() is None:
                pygame.mixer.init(frequency=22050, size=-16, channels=1)
            mixer = pygame.mixer.get_init()
            if mixer is None:
                raise pygame.error("the mixer did not start")
            rate, size, channels = mixer
            if size not in (-16, 16):
                raise pygame.error(f"unsupported mixer sample size {size}")
            samples = beep_samples(int(rate), int(channels))
            return pygame.mixer.Sound(buffer=samples.tobytes())
        except (pygame.error, NotImplementedError, OSError, ValueError, TypeError) as exc:
            self.audio_error = str(exc) or type(exc).__name__
            return None

    @property
    def audio(self) -> bool:
        """Whether the alert can beep."""
        return self._beep is not None

    @property
    def gamepad(self) -> str | None:
        """The opened gamepad's name, or None."""
        return None if self._joystick is None else self._joystick.get_name()

    # ------------------------------------------------------------------ loop hooks

    def wrap_rule(self, rule: Rule) -> Rule:
        """The collection's ``rule_wrapper``: ``rule`` plus the human's take-over key."""
        return HumanOverride(rule, self)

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
        """Close the window, the gamepad and the audio (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._joystick is not None:
            self._joystick.quit()
        pygame.joystick.quit()
        if pygame.mixer.get_init() is not None:
            pygame.mixer.quit()
        pygame.font.quit()
        pygame.display.quit()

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
        self._show(x, y, float(track.heading[0]), 0)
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
        self._prev_by_rule = by_rule
        self.forced_steps += forced
        self.controller = "human (key)" if forced else "human (rule)" if by_rule else "novice"
        self.last_decision, self.last_ctx = decision, ctx
        if decision.expert_controls:
            applied = float(decision.expert_steer)  # type: ignore[arg-type]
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
        self._show(state.x, state.y, state.yaw, proj.index)

    def _show(self, x: float, y: float, yaw: float, hint: int | None) -> None:
        self._shown = (x, y, yaw, hint)
        self._frame_dirty = True

    def _alert(self) -> None:
        now = self.clock.time()
        self._alert_until = now + self.settings.alert_s
        if self._beep is not None and now - self._last_beep >= self.settings.beep_gap_s:
            try:
                self._beep.play()
                self.beeps += 1
            except pygame.error:
                pass
            self._last_beep = now

    # ------------------------------------------------------------------ events and drawing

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
                f"{self.step} step(s); the steps driven so far stay in the log's .partial "
                f"file, readable with rgdagger.datasets.log.LogReader"
            )

    def _tick(self, now: float) -> None:
        self._pump(now)
        self._draw(now)

    def _wait_for_start(self) -> None:
        period = 1.0 / self.settings.fps
        while not self.input.started:
            self._tick(self.clock.time())
            self.clock.sleep(period)
        self.input.wheel.centre()

    def _frame(self) -> Any:
        if self._frame_dirty and self._shown is not None and self._track is not None:
            x, y, yaw, hint = self._shown
            frame = self._camera.render(self._track, x, y, yaw, hint=hint)
            h, w = frame.shape[:2]
            surface = pygame.image.frombuffer(frame.tobytes(), (w, h), "RGB")
            area = self._frame_rect
            scale = min(area.width / w, area.height / h)
            size = (max(1, int(w * scale)), max(1, int(h * scale)))
            self._frame_surface = pygame.transform.smoothscale(surface, size)
            self._frame_dirty = False
        return self._frame_surface

    def _text(self, text: str, pos: tuple[int, int], colour: str = "text", big=False) -> Any:
        font = self._big_font if big else self._font
        surface = font.render(text, True, _COLOURS[colour])
        return self._screen.blit(surface, pos)

    def _draw(self, now: float) -> None:
        screen, area = self._screen, self._frame_rect
        screen.fill(_COLOURS["bg"])
        frame = self._frame()
        if frame is not None:
            screen.blit(frame, frame.get_rect(center=area.center))
        human = self.controller.startswith("human")
        if now < self._alert_until:
            flash = "alert_a" if int(now * 8) % 2 == 0 else "alert_b"
            pygame.draw.rect(screen, _COLOURS[flash], area, 10)
            label = self._big_font.render("TAKE OVER", True, _COLOURS[flash])
            box = label.get_rect(center=(area.centerx, area.top + 50)).inflate(24, 12)
            pygame.draw.rect(screen, (0, 0, 0), box)
            screen.blit(label, label.get_rect(center=box.center))
        elif human:
            pygame.draw.rect(screen, _COLOURS["human"], area, 4)
        if not self.input.started and self.wait_for_start and self.step == 0:
            self._text("Press ENTER (or a gamepad button) to start - ESC quits", (20, 20))
        self._draw_bar(human)
        pygame.display.flip()

    def _draw_bar(self, human: bool) -> None:
        w = self._screen.get_width()
        top = self._frame_rect.bottom + 6
        who = {"human (key)": "YOU DRIVE (take-over key)", "human (rule)": "YOU DRIVE (rule)"}
        label = who.get(self.controller, "NOVICE DRIVES")
        self._text(label, (10, top), "human" if human else "novice")
        info = f"track {self.track_index + 1}  step {self.step}  falls {self.falls}"
        if self.late_steps:
            info += f"  late {self.late_steps}"
        self._text(info, (300, top), "dim")
        ctx, decision = self.last_ctx, self.last_decision
        line = ""
        if ctx is not None:
            sig = ctx.signals
            line = f"signalLane {sig.signal_lane:.2f}  signalOrient {sig.signal_orient:.2f}"
            if decision is not None:
                for name, value in decision.inputs.as_record().items():
                    if value is not None:
                        line += f"  {name.removeprefix('rule_')} {value:.3f}"
        self._text(line, (10, top + 22), "text")
        self._draw_gauge(pygame.Rect(10, top + 50, 240, 14))
        keys = "LEFT/RIGHT steer   SPACE hold: take over   T toggle   ESC quit"
        if self._joystick is not None:
            keys = "pad: stick steers   A hold: take over   Y toggle   ESC quit"
        self._text(keys, (min(270, w - 10), top + 48), "dim")

    def _draw_gauge(self, rect: Any) -> None:
        """Steering: white = the human's wheel, blue = applied; left of centre = turning left."""
        screen = self._screen
        pygame.draw.rect(screen, _COLOURS["gauge"], rect, 1)
        pygame.draw.line(screen, _COLOURS["dim"], rect.midtop, rect.midbottom)

        def x_of(steer: float) -> int:
            return int(rect.centerx - steer * (rect.width / 2 - 2))

        applied = self.applied
        if applied is not None:
            pygame.draw.line(
                screen,
                _COLOURS["novice"],
                (x_of(applied), rect.top),
                (x_of(applied), rect.bottom),
                3,
            )
        wheel = self.input.steer
        pygame.draw.rect(screen, _COLOURS["text"], (x_of(wheel) - 2, rect.top + 2, 5, rect.h - 4))
