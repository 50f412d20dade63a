"""Config section of the driver-view camera."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CameraConfig:
    """A forward pinhole camera; frames are rendered at (height, width) on the CPU."""

    width: int = 200
    """Rendered width in pixels (the network takes 200)."""
    height: int = 66
    """Rendered height in pixels (the network takes 66)."""
    fov_deg: float = 70.0
    """Horizontal field of view."""
    mount_height_m: float = 1.3
    """Camera height above the road."""
    pitch_deg: float = 8.0
    """Downward tilt of the camera."""
    view_distance_m: float = 60.0
    """How far ahead road is drawn."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 16 <= v <= 4096:
                raise ValueError(f"camera.{name} must be an integer in [16, 4096], got {v!r}")
        if not 10.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"camera.fov_deg must be in [10, 150], got {self.fov_deg}")
        if self.mount_height_m <= 0 or self.view_distance_m <= 0:
            raise ValueError("camera.mount_height_m and view_distance_m must be positive")
