"""Config section of the driver-view camera."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal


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
    """How far ahead road is drawn; distance haze hides the road's end there."""
    texture_filter: Literal["auto", "nearest", "linear"] = "auto"
    """Ground texture sampling: 'auto' is nearest below 320 px width (fast) and linear above."""
    markings_center: bool = True
    """Draw the dashed centre line where the theme has one."""
    roadside_objects: bool = True
    """Draw the theme's kerbs, posts and buildings."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 16 <= v <= 4096:
                raise ValueError(f"camera.{name} must be an integer in [16, 4096], got {v!r}")
        if not 10.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"camera.fov_deg must be in [10, 150], got {self.fov_deg}")
        if self.mount_height_m <= 0 or self.view_distance_m <= 0:
            raise ValueError("camera.mount_height_m and view_distance_m must be positive")
        if not 0.5 <= self.pitch_deg <= 45.0:
            raise ValueError(f"camera.pitch_deg must be in [0.5, 45], got {self.pitch_deg}")
        half_v = math.degrees(
            math.atan(math.tan(math.radians(self.fov_deg / 2)) * self.height / self.width)
        )
        if self.pitch_deg + half_v >= 89.0:
            raise ValueError(
                f"camera.pitch_deg = {self.pitch_deg} with a vertical half-FOV of {half_v:.1f} "
                "deg looks straight down"
            )

    @property
    def is_network_size(self) -> bool:
        """Whether frames are already the network's 66x200."""
        return (self.height, self.width) == (66, 200)
