"""Camera rigs for the procedural generator: look-at poses, intrinsics from a field of view, and
the view parameters along a capture path (context views with a gap, targets between them).

World frame of the generated scenes: y up, floor at y = 0. Poses are OpenCV ``w2c`` (x right,
y down, z forward), float64 numpy.
"""

from __future__ import annotations

import math

import numpy as np

from pointweave.poses import look_at_one

__all__ = ["look_at", "intrinsics_from_fov", "sample_fov", "view_parameters", "WORLD_UP", "roll_pitch_yaw"]

WORLD_UP = np.array([0.0, 1.0, 0.0])


def look_at(eye: np.ndarray, target: np.ndarray, roll_deg: float = 0.0, up: np.ndarray = WORLD_UP) -> np.ndarray:
    """OpenCV ``w2c`` ``(4, 4)`` of a camera at ``eye`` looking at ``target``, rolled about its axis, in
    the generated scenes' y-up world (:func:`pointweave.poses.look_at_one`)."""
    return look_at_one(eye, target, up, roll_deg)


def roll_pitch_yaw(eye: np.ndarray, yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """``w2c`` of a camera at ``eye`` heading ``yaw`` (0 = +z, about world up), pitched up by ``pitch``."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    forward = np.array([math.sin(yaw) * math.cos(pitch), math.sin(pitch), math.cos(yaw) * math.cos(pitch)])
    return look_at(eye, eye + forward, roll_deg)


def sample_fov(rng: np.random.Generator, fov_range_deg: tuple[float, float]) -> float:
    """Horizontal field of view in degrees, log-uniform so narrow lenses are as common as wide ones."""
    lo, hi = fov_range_deg
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def intrinsics_from_fov(fov_x_deg: float, height: int, width: int, principal_offset: tuple[float, float] = (0, 0),
                        aspect: float = 1.0) -> np.ndarray:
    """Pixel ``K`` ``(3, 3)`` with horizontal FOV ``fov_x_deg`` for a centred principal point;
    ``principal_offset`` moves it by that fraction of the image size, ``aspect`` = fy / fx."""
    cx = width / 2 + principal_offset[0] * width
    cy = height / 2 + principal_offset[1] * height
    target = math.radians(fov_x_deg)
    # Solve atan(cx / f) + atan((W - cx) / f) = fov by bisection, so an off-centre principal
    # point keeps exactly the requested field of view (the FOV falls monotonically with f).
    lo, hi = 1e-3 * width, 1e4 * width
    for _ in range(80):
        fx = math.sqrt(lo * hi)
        if math.atan(cx / fx) + math.atan((width - cx) / fx) > target:
            lo = fx
        else:
            hi = fx
    K = np.eye(3)
    K[0, 0], K[1, 1] = fx, fx * aspect
    K[0, 2], K[1, 2] = cx, cy
    return K


def view_parameters(rng: np.random.Generator, num_context: int, num_target: int,
                    extrapolate: float = 0.0) -> tuple[np.ndarray, list[int], list[int]]:
    """Path parameters in [0, 1] for all views in capture order, and which are context / target.

    Context views sit at evenly spaced parameters from 0 to 1 (the first and last bound the
    gap); targets are uniform between them (the RealEstate10K protocol), or up to
    ``extrapolate`` beyond either end.
    """
    context = np.linspace(0.0, 1.0, num_context) if num_context > 1 else np.zeros(1)
    targets = rng.uniform(-extrapolate, 1.0 + extrapolate, num_target)
    if num_context == 1:
        targets = rng.uniform(0.0, 1.0, num_target)
    params = np.concatenate([context, targets])
    is_context = np.concatenate([np.ones(num_context, bool), np.zeros(num_target, bool)])
    order = np.argsort(params, kind="stable")
    params, is_context = params[order], is_context[order]
    return params, [int(i) for i in np.flatnonzero(is_context)], [int(i) for i in np.flatnonzero(~is_context)]
