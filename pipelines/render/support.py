"""How well the capture supports a camera: distance to the nearest photo and viewing-direction agreement.

One measure, used everywhere a path is judged (``auto`` paths, the warning for a user's own path,
``_support.png``, the per-frame figures in ``_cameras.json``, the viewer's overlay):

- ``distance_spacings``: distance from the frame's centre to the nearest capture camera centre, in
  units of the capture's *spacing* (the median distance from each capture camera to its nearest
  neighbour), so the figure means the same on a tabletop and a city block;
- ``angle_deg``: angle between the frame's optical axis and that nearest camera's.

A path is *supported* when its 95th percentiles stay within :data:`MAX_SPACINGS` and
:data:`MAX_ANGLE_DEG` (the fly-through issue's bounds: beyond them the frames show what no photo saw).
All cameras are OpenCV w2c ``(N, 4, 4)`` in one frame (any frame: the measure is similarity invariant).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pointweave import poses
from pointweave.poses import as_numpy as _np

__all__ = ["CaptureGeometry", "FrameSupport", "MAX_ANGLE_DEG", "MAX_SPACINGS", "capture_geometry", "frame_support",
           "support_image", "save_support_png"]

MAX_SPACINGS = 1.5
MAX_ANGLE_DEG = 30.0


@dataclass
class CaptureGeometry:
    """The capture cameras as the support measure sees them.

    Attributes:
        centres: ``(N, 3)`` camera centres.
        forwards: ``(N, 3)`` unit optical axes.
        spacing: median nearest-neighbour distance between centres (> 0).
    """

    centres: np.ndarray
    forwards: np.ndarray
    spacing: float


def capture_geometry(w2c) -> CaptureGeometry:
    """:class:`CaptureGeometry` of capture cameras w2c ``(N, 4, 4)``.

    Coincident cameras (a tripod turning, duplicated video frames) would make the spacing 0, so
    distances of zero are left out of the median; with a single camera, or all at one place, the
    spacing falls back to 1 (a distance then reads in the frame's own units).
    """
    w2c = _np(w2c)
    centres = poses.centres(w2c)
    spacing = 1.0
    if len(centres) > 1:
        dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        dist[np.eye(len(centres), dtype=bool)] = np.inf
        extent = float(np.ptp(centres, axis=0).max())
        dist[dist <= max(1e-12, 1e-6 * extent)] = np.inf
        nearest = dist.min(axis=1)
        nearest = nearest[np.isfinite(nearest)]
        if nearest.size:
            spacing = float(np.median(nearest))
    return CaptureGeometry(centres, poses.forwards(w2c), spacing)


@dataclass
class FrameSupport:
    """Per-frame support of a path ``(F,)`` each, and its summary."""

    nearest: np.ndarray
    distance_spacings: np.ndarray
    angle_deg: np.ndarray

    @property
    def p95_distance_spacings(self) -> float:
        return float(np.percentile(self.distance_spacings, 95))

    @property
    def p95_angle_deg(self) -> float:
        return float(np.percentile(self.angle_deg, 95))

    @property
    def supported(self) -> bool:
        return self.p95_distance_spacings <= MAX_SPACINGS and self.p95_angle_deg <= MAX_ANGLE_DEG

    def summary(self) -> dict:
        return {"p95_distance_spacings": self.p95_distance_spacings, "p95_angle_deg": self.p95_angle_deg,
                "max_distance_spacings": float(self.distance_spacings.max()),
                "max_angle_deg": float(self.angle_deg.max()), "supported": self.supported,
                "bounds": {"distance_spacings": MAX_SPACINGS, "angle_deg": MAX_ANGLE_DEG}}

    def per_frame(self, names: list[str] | None = None) -> list[dict]:
        rows = []
        for i, (n, d, a) in enumerate(zip(self.nearest, self.distance_spacings, self.angle_deg, strict=True)):
            row = {"frame": i, "nearest_view": int(n), "distance_spacings": round(float(d), 4),
                   "angle_deg": round(float(a), 3)}
            if names is not None:
                row["nearest_name"] = names[int(n)]
            rows.append(row)
        return rows


def frame_support(path_w2c, capture: CaptureGeometry) -> FrameSupport:
    """Support of each path camera ``(F, 4, 4)`` against ``capture`` (same frame)."""
    path_w2c = _np(path_w2c)
    centres = poses.centres(path_w2c)
    dist = np.linalg.norm(centres[:, None] - capture.centres[None], axis=-1)
    nearest = dist.argmin(axis=1)
    cos = np.einsum("fi,fi->f", poses.forwards(path_w2c), capture.forwards[nearest])
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return FrameSupport(nearest, dist[np.arange(len(nearest)), nearest] / capture.spacing, angle)


def _top_axes(capture: CaptureGeometry, up: np.ndarray | None) -> np.ndarray:
    """Two world axes spanning the ground plane (orthogonal to ``up``), ``(2, 3)``."""
    if up is None:  # the cameras' mean "up" is -y; with no hint take the plane of largest spread
        spread = capture.centres - capture.centres.mean(0)
        _, _, vt = np.linalg.svd(spread if len(spread) > 2 else np.eye(3))
        up = vt[2]
    up = up / max(np.linalg.norm(up), 1e-12)
    a = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(up, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(up, a)])


def support_image(capture: CaptureGeometry, path_w2c, support: FrameSupport, up=None, size: int = 640) -> np.ndarray:
    """Top view ``(size, size, 3)`` uint8 RGB: capture cameras as black ticks (position and
    viewing direction), the path as dots coloured green (on a photo) → red (at or beyond the
    distance bound); a legend gives the p95 figures."""
    path_w2c = _np(path_w2c)
    axes = _top_axes(capture, None if up is None else _np(up))
    cap2 = capture.centres @ axes.T
    path2 = poses.centres(path_w2c) @ axes.T
    everything = np.concatenate([cap2, path2])
    lo, hi = everything.min(0), everything.max(0)
    span = max(float((hi - lo).max()), 1e-9)
    margin, legend = 40, 50
    scale = (size - 2 * margin - legend) / span

    def px(p2: np.ndarray) -> tuple[int, int]:
        q = (p2 - lo) * scale + margin
        return int(round(q[0])), int(round(size - legend - q[1]))

    img = np.full((size, size, 3), 255, np.uint8)
    tick = 0.6 * capture.spacing * scale
    fwd2 = capture.forwards @ axes.T
    for c, f in zip(cap2, fwd2, strict=True):
        p = px(c)
        f = f / max(np.linalg.norm(f), 1e-9)
        q = (int(round(p[0] + f[0] * max(tick, 8))), int(round(p[1] - f[1] * max(tick, 8))))
        cv2.line(img, p, q, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.circle(img, p, 3, (0, 0, 0), -1, cv2.LINE_AA)
    pts = [px(p) for p in path2]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        cv2.line(img, a, b, (160, 160, 160), 1, cv2.LINE_AA)
    for p, d in zip(pts, support.distance_spacings, strict=True):
        t = float(np.clip(d / MAX_SPACINGS, 0.0, 1.0))
        colour = (int(255 * t), int(200 * (1 - t)), 0)
        cv2.circle(img, p, 3, colour, -1, cv2.LINE_AA)
    text = (f"p95 distance {support.p95_distance_spacings:.2f} spacings (<= {MAX_SPACINGS:g}), "
            f"p95 angle {support.p95_angle_deg:.1f} deg (<= {MAX_ANGLE_DEG:g})")
    cv2.putText(img, text, (10, size - 28), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "black: photos   dots: frames, green on a photo -> red off it", (10, size - 10),
                cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def save_support_png(path: str | os.PathLike, capture: CaptureGeometry, path_w2c, support: FrameSupport,
                     up=None, overwrite: bool = True) -> Path:
    """:func:`support_image` written atomically."""
    from pointweave.atomic import atomic_file
    from pointweave.images import save_image

    path = Path(path)
    with atomic_file(path, overwrite=overwrite) as tmp:
        save_image(tmp, support_image(capture, path_w2c, support, up=up))
    return path
