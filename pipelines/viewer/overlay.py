"""The support overlay: how far the live camera is from what the photos saw.

The measure is the fly-through's (:mod:`pipelines.render.support`): distance to the nearest capture camera in
capture spacings and the angle to its view. ``level`` is ``max(distance / MAX_SPACINGS, angle /
MAX_ANGLE_DEG)``: at most 1 inside the bounds the fly-through warns at. The tint leaves a supported
view untouched but for a thin green frame, and turns an unsupported one red in proportion to how far out
it is, with a red frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.render.support import MAX_ANGLE_DEG, MAX_SPACINGS, CaptureGeometry, frame_support

__all__ = ["SupportReading", "read_support", "tint"]


@dataclass
class SupportReading:
    """Support of one camera: nearest capture view, distance (spacings), angle (degrees), level."""

    nearest: int
    distance_spacings: float
    angle_deg: float

    @property
    def level(self) -> float:
        return max(self.distance_spacings / MAX_SPACINGS, self.angle_deg / MAX_ANGLE_DEG)

    @property
    def supported(self) -> bool:
        return self.distance_spacings <= MAX_SPACINGS and self.angle_deg <= MAX_ANGLE_DEG

    def text(self, names: list[str] | None = None) -> str:
        name = names[self.nearest] if names else str(self.nearest)
        verdict = "inside the photos' support" if self.supported else "OUTSIDE the photos' support"
        return (f"{verdict}: {self.distance_spacings:.2f} capture spacings from {name} (<= {MAX_SPACINGS:g}), "
                f"{self.angle_deg:.0f} deg from its view (<= {MAX_ANGLE_DEG:g})")


def read_support(w2c, capture: CaptureGeometry) -> SupportReading:
    """:class:`SupportReading` of one camera ``w2c (4, 4)`` (capture's frame)."""
    s = frame_support(np.asarray(w2c, dtype=np.float64).reshape(1, 4, 4), capture)
    return SupportReading(int(s.nearest[0]), float(s.distance_spacings[0]), float(s.angle_deg[0]))


def tint(image: np.ndarray, reading: SupportReading, border: int | None = None) -> np.ndarray:
    """``image (H, W, 3)`` uint8 with the overlay: a green frame when supported; past the bounds the
    whole frame mixed towards red (up to 60 % at twice the bound) and a red frame."""
    out = image.astype(np.float32)
    H, W = out.shape[:2]
    b = border if border is not None else max(1, min(H, W) // 32)
    if reading.supported:
        colour = np.array([40, 200, 60], np.float32)
    else:
        colour = np.array([230, 30, 30], np.float32)
        alpha = float(np.clip(0.3 * reading.level, 0.0, 0.6))
        out = out * (1 - alpha) + colour * alpha
    out[:b], out[-b:], out[:, :b], out[:, -b:] = colour, colour, colour, colour
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
