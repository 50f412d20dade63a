"""The live human's inputs: a keyboard wheel, a gamepad axis, the take-over keys.

Pure logic fed with pygame events (:class:`HumanInput`), so tests drive it with constructed
events; the live session (``rgdagger.collect.human``) pumps the window's events into it.

Sign convention: steering > 0 turns left (the simulator's yaw grows counter-clockwise, see
``rgdagger.collect.vehicle``). LEFT moves the wheel towards +1, RIGHT towards -1; a gamepad
stick pushed right (axis > 0) steers right (steering < 0).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame

__all__ = ["HumanInput", "KeyboardWheel", "WheelSettings", "gamepad_steer"]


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
