"""The live human's window: a pygame-ce display, an optional gamepad and the alert sound.

:class:`LiveWindow` opens them (a failed open closes what it opened), renders the pose it was
last shown with the config's camera, flashes "TAKE OVER" while an alert lasts, and draws the
status bar of a live session (:class:`LiveStatus`: who drives, counts, the rule's inputs, the
steering gauge). The session logic (pacing, prediction, the hooks) is
``rgdagger.collect.human``.
"""

from __future__ import annotations

import math
import os
from typing import Any, Protocol

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame

from rgdagger.collect.camera import Camera
from rgdagger.collect.human_input import HumanInput
from rgdagger.collect.rule_types import Decision, RuleContext
from rgdagger.datasets.track import Track
from rgdagger.errors import RgDaggerError

__all__ = ["LiveStatus", "LiveWindow", "LiveWindowError", "beep_samples"]


class LiveWindowError(RgDaggerError):
    """The live window could not be opened (no display, no video driver)."""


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


class LiveStatus(Protocol):
    """What the status bar shows of a live session (``LiveSession`` has these attributes)."""

    controller: str
    """Who drives now: 'human (key)', 'human (rule)' or 'novice'."""
    track_index: int
    step: int
    falls: int
    late_steps: int
    last_ctx: RuleContext | None
    last_decision: Decision | None
    applied: float | None
    """Steering applied at the last step, None before the first."""
    input: HumanInput
    wait_for_start: bool


class LiveWindow:
    """The pygame-ce window, the gamepad (``joystick``: its index; None takes the first one
    connected, if any) and the alert sound (None without an audio device)."""

    def __init__(self, camera: Camera, size: tuple[int, int], joystick: int | None) -> None:
        self._camera = camera
        self._track: Track | None = None
        self._shown: tuple[float, float, float, int | None] | None = None
        self._frame_surface: Any = None
        self._frame_dirty = False
        self._alert_until = -math.inf
        self._closed = False
        self.joystick: Any = None
        """The opened gamepad (a ``pygame.joystick.Joystick``), or None."""
        self._open_window(size)
        try:
            self.joystick = self._open_joystick(joystick)
            self._beep = self._open_audio()
        except BaseException:
            self.close()
            raise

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
        return None if self.joystick is None else self.joystick.get_name()

    def show(self, track: Track | None, x: float, y: float, yaw: float, hint: int | None) -> None:
        """Render this pose on ``track`` at the next redraw."""
        self._track = track
        self._shown = (x, y, yaw, hint)
        self._frame_dirty = True

    def flash(self, until: float) -> None:
        """Flash the TAKE OVER banner until the clock reads ``until`` (-inf clears it)."""
        self._alert_until = until

    def alerting(self, now: float) -> bool:
        """Whether the TAKE OVER banner shows at ``now``."""
        return now < self._alert_until

    def beep(self) -> bool:
        """Play the alert sound; whether it played."""
        try:
            self._beep.play()
        except pygame.error:
            return False
        return True

    def close(self) -> None:
        """Close the window, the gamepad and the audio (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self.joystick is not None:
            self.joystick.quit()
        pygame.joystick.quit()
        if pygame.mixer.get_init() is not None:
            pygame.mixer.quit()
        pygame.font.quit()
        pygame.display.quit()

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

    def draw(self, now: float, status: LiveStatus) -> None:
        """Redraw: the driver view (flashing TAKE OVER while an alert lasts), the status bar."""
        screen, area = self._screen, self._frame_rect
        screen.fill(_COLOURS["bg"])
        frame = self._frame()
        if frame is not None:
            screen.blit(frame, frame.get_rect(center=area.center))
        human = status.controller.startswith("human")
        if self.alerting(now):
            flash = "alert_a" if int(now * 8) % 2 == 0 else "alert_b"
            pygame.draw.rect(screen, _COLOURS[flash], area, 10)
            label = self._big_font.render("TAKE OVER", True, _COLOURS[flash])
            box = label.get_rect(center=(area.centerx, area.top + 50)).inflate(24, 12)
            pygame.draw.rect(screen, (0, 0, 0), box)
            screen.blit(label, label.get_rect(center=box.center))
        elif human:
            pygame.draw.rect(screen, _COLOURS["human"], area, 4)
        if not status.input.started and status.wait_for_start and status.step == 0:
            self._text("Press ENTER (or a gamepad button) to start - ESC quits", (20, 20))
        self._draw_bar(status, human)
        pygame.display.flip()

    def _draw_bar(self, status: LiveStatus, human: bool) -> None:
        w = self._screen.get_width()
        top = self._frame_rect.bottom + 6
        who = {"human (key)": "YOU DRIVE (take-over key)", "human (rule)": "YOU DRIVE (rule)"}
        label = who.get(status.controller, "NOVICE DRIVES")
        self._text(label, (10, top), "human" if human else "novice")
        info = f"track {status.track_index + 1}  step {status.step}  falls {status.falls}"
        if status.late_steps:
            info += f"  late {status.late_steps}"
        self._text(info, (300, top), "dim")
        ctx, decision = status.last_ctx, status.last_decision
        line = ""
        if ctx is not None:
            sig = ctx.signals
            line = f"signalLane {sig.signal_lane:.2f}  signalOrient {sig.signal_orient:.2f}"
            if decision is not None:
                for name, value in decision.inputs.as_record().items():
                    if value is not None:
                        line += f"  {name.removeprefix('rule_')} {value:.3f}"
        self._text(line, (10, top + 22), "text")
        self._draw_gauge(pygame.Rect(10, top + 50, 240, 14), status)
        keys = "LEFT/RIGHT steer   SPACE hold: take over   T toggle   ESC quit"
        if self.joystick is not None:
            keys = "pad: stick steers   A hold: take over   Y toggle   ESC quit"
        self._text(keys, (min(270, w - 10), top + 48), "dim")

    def _draw_gauge(self, rect: Any, status: LiveStatus) -> None:
        """Steering: white = the human's wheel, blue = applied; left of centre = turning left."""
        screen = self._screen
        pygame.draw.rect(screen, _COLOURS["gauge"], rect, 1)
        pygame.draw.line(screen, _COLOURS["dim"], rect.midtop, rect.midbottom)

        def x_of(steer: float) -> int:
            return int(rect.centerx - steer * (rect.width / 2 - 2))

        applied = status.applied
        if applied is not None:
            pygame.draw.line(
                screen,
                _COLOURS["novice"],
                (x_of(applied), rect.top),
                (x_of(applied), rect.bottom),
                3,
            )
        wheel = status.input.steer
        pygame.draw.rect(screen, _COLOURS["text"], (x_of(wheel) - 2, rect.top + 2, 5, rect.h - 4))
