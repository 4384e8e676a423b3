"""Camera trajectories for fly-throughs, in the normalized frame (OpenCV w2c 4x4, pixel K).

- :func:`interpolate`: a smooth path through the input cameras in capture order. Centres
  follow a C2 cubic spline, rotations scipy's ``RotationSpline`` (C2 in angular rate), so
  there is no kink at the keys, which a piecewise slerp would have. Intrinsics follow a
  monotone PCHIP (no focal overshoot). Every key is a frame of the output.
- :func:`orbit`: a circle around the look-at point (object captures).
- :func:`spiral`: LLFF's ``render_path_spiral`` (forward-facing captures).
- :func:`classify_layout` / :func:`auto_trajectory` pick one of the three from the cameras.

Camera-path files (nerfstudio ``camera_path.json``, our camera lists) are
:mod:`pipelines.render.camera_files`; the pose math (centres, look-at, world up) is
:mod:`pointweave.poses`.

Tensors in, float64 tensors out; the work is on a few hundred 4x4 matrices, so it runs in
numpy/scipy on the CPU.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.spatial.transform import Rotation, RotationSpline
from torch import Tensor

from pointweave import poses
from pointweave.poses import as_numpy as _np
from pointweave.poses import as_tensor as _out

__all__ = [
    "LAYOUTS",
    "auto_trajectory",
    "capture_order",
    "classify_layout",
    "interpolate",
    "key_frame_indices",
    "orbit",
    "spiral",
]

LAYOUTS = ("object", "forward", "walk")


# ----------------------------------------------------------------------------------------------
# small helpers (numpy, float64)

def _check_keys(w2c_keys, K_keys) -> tuple[np.ndarray, np.ndarray]:
    w2c = _np(w2c_keys)
    K = _np(K_keys)
    if w2c.ndim != 3 or w2c.shape[1:] != (4, 4) or w2c.shape[0] < 1:
        raise ValueError(f"w2c_keys must be (N, 4, 4), got {w2c.shape}")
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (w2c.shape[0], 3, 3)).copy()
    if K.shape != (w2c.shape[0], 3, 3):
        raise ValueError(f"K_keys must be (N, 3, 3) or (3, 3), got {K.shape}")
    return w2c, K


def _mean_frame(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average camera (LLFF ``poses_avg``): mean centre, mean forward, an up orthogonal to it."""
    C = poses.centres(w2c).mean(0)
    fwd = poses.unit(w2c[..., 2, :3].sum(0))
    up = poses.ups(w2c).sum(0)
    up = poses.unit(up - fwd * (up @ fwd))
    return C, fwd, up


# ----------------------------------------------------------------------------------------------
# interpolation through the keys

def key_frame_indices(w2c_keys, num_frames: int, alpha: float = 1.0) -> np.ndarray:
    """Frame index of every key ``(N,)`` in a path of ``num_frames`` frames.

    Frames are shared out in proportion to ``d_i ** alpha``, with ``d_i`` the distance between
    consecutive centres plus their rotation angle scaled so that a 180° turn counts like the
    whole camera extent (pure rotations still get frames). ``alpha = 1`` (chord length) gives
    a near-constant on-screen speed, what a fly-through wants; ``alpha = 0.5`` is the
    centripetal parameterization. Every segment gets at least one frame.
    """
    w2c = _np(w2c_keys)
    N = w2c.shape[0]
    if N == 1:
        return np.zeros(1, dtype=np.int64)
    if num_frames < N:
        raise ValueError(f"interpolating {N} keys needs at least {N} frames, got {num_frames}")
    C = poses.centres(w2c)
    extent = max(float(np.linalg.norm(C - C.mean(0), axis=-1).max()) * 2, 1e-9)
    step = np.linalg.norm(np.diff(C, axis=0), axis=-1)
    rel = Rotation.from_matrix(w2c[1:, :3, :3]) * Rotation.from_matrix(w2c[:-1, :3, :3]).inv()
    angle = rel.magnitude()
    d = step + angle / math.pi * extent
    if d.max() <= 0:
        d = np.ones_like(d)
    s = np.maximum(d, 1e-6 * d.max()) ** alpha
    idx = np.rint(np.concatenate([[0.0], np.cumsum(s)]) / s.sum() * (num_frames - 1)).astype(np.int64)
    for i in range(1, N):  # strictly increasing, ends fixed
        idx[i] = max(idx[i], idx[i - 1] + 1)
    idx[-1] = num_frames - 1
    for i in range(N - 2, -1, -1):
        idx[i] = min(idx[i], idx[i + 1] - 1)
    return idx


def capture_order(w2c) -> Tensor:
    """An order ``(N,)`` of cameras ``(N, 4, 4)`` along the capture, for unordered inputs.

    A greedy nearest-neighbour chain over :func:`key_frame_indices`' pose distance, started at
    the camera farthest from the centroid (an end of the path). Scenes whose views are already
    in capture order (video frames, COLMAP images sorted by name) should not need this.
    """
    w2c = _np(w2c)
    N = w2c.shape[0]
    C = poses.centres(w2c)
    extent = max(float(np.linalg.norm(C - C.mean(0), axis=-1).max()) * 2, 1e-9)
    R = Rotation.from_matrix(w2c[:, :3, :3])
    angle = np.stack([(R * R[i].inv()).magnitude() for i in range(N)])
    dist = np.linalg.norm(C[:, None] - C[None], axis=-1) + angle / math.pi * extent
    order = [int(np.linalg.norm(C - C.mean(0), axis=-1).argmax())]
    left = set(range(N)) - set(order)
    while left:
        nxt = min(left, key=lambda j: dist[order[-1], j])
        order.append(nxt)
        left.remove(nxt)
    return torch.tensor(order, dtype=torch.int64)


def interpolate(w2c_keys, K_keys, num_frames: int, alpha: float = 1.0) -> tuple[Tensor, Tensor]:
    """A smooth path through the keys in the given (capture) order.

    Args:
        w2c_keys: ``(N, 4, 4)`` key cameras in capture order.
        K_keys: ``(N, 3, 3)`` (or one ``(3, 3)``) key intrinsics.
        num_frames: F >= N output frames; key i is frame ``key_frame_indices(...)[i]`` exactly.
        alpha: knot spacing exponent (see :func:`key_frame_indices`).
    Returns:
        w2c ``(F, 4, 4)`` and K ``(F, 3, 3)``, float64.
    """
    w2c, K = _check_keys(w2c_keys, K_keys)
    N = w2c.shape[0]
    if N == 1:
        return _out(np.repeat(w2c, num_frames, 0)), _out(np.repeat(K, num_frames, 0))
    knots = key_frame_indices(w2c, num_frames, alpha).astype(np.float64)
    times = np.arange(num_frames, dtype=np.float64)
    # Parameter = frame index, so uniform sampling keeps the spline's smoothness in the frames.
    centres = CubicSpline(knots, poses.centres(w2c), bc_type="natural")(times)
    rotations = RotationSpline(knots, Rotation.from_matrix(w2c[:, :3, :3]))(times).as_matrix()
    out_K = PchipInterpolator(knots, K.reshape(N, 9))(times).reshape(num_frames, 3, 3)
    out_w2c = poses.w2c_from(rotations, centres)
    out_w2c[knots.astype(np.int64)] = w2c  # exact keys, not 1e-16 away
    out_K[knots.astype(np.int64)] = K
    return _out(out_w2c), _out(out_K)


# ----------------------------------------------------------------------------------------------
# orbit and spiral

def orbit(w2c_keys, K_keys, num_frames: int, center=None, up=None, radius: float | None = None,
          height: float | None = None, turns: float = 1.0) -> tuple[Tensor, Tensor]:
    """Cameras on a circle around ``center``, all looking at it.

    Defaults come from the keys: ``center`` the :func:`~pointweave.poses.look_at_point`, ``up``
    :func:`~pointweave.poses.world_up`, ``radius`` and ``height`` the keys' mean horizontal distance
    from and mean height above the centre; the orbit starts at the first key's azimuth and runs ``turns`` times round
    (the last frame stops one step short of the first, so a loop plays seamlessly).
    K is the first key's. Returns w2c ``(F, 4, 4)``, K ``(F, 3, 3)``.
    """
    w2c, K = _check_keys(w2c_keys, K_keys)
    centre = _np(poses.look_at_point(w2c) if center is None else center)
    up_vec = poses.unit(poses.world_up(w2c) if up is None else _np(up))
    offsets = poses.centres(w2c) - centre
    heights = offsets @ up_vec
    horizontal = offsets - heights[:, None] * up_vec
    r = float(np.linalg.norm(horizontal, axis=-1).mean()) if radius is None else float(radius)
    h = float(heights.mean()) if height is None else float(height)
    if r <= 0:
        raise ValueError("orbit radius must be positive (are all cameras above the centre?)")
    a = horizontal[0] if np.linalg.norm(horizontal[0]) > 1e-9 else np.cross(up_vec, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-9:
        a = np.cross(up_vec, [0.0, 1.0, 0.0])
    a = poses.unit(a)
    b = np.cross(up_vec, a)
    theta = np.linspace(0.0, 2 * math.pi * turns, num_frames, endpoint=False)
    eyes = centre + r * (np.cos(theta)[:, None] * a + np.sin(theta)[:, None] * b) + h * up_vec
    w2c_path = poses.look_at_w2c(eyes, np.broadcast_to(centre, eyes.shape), up_vec)
    return _out(w2c_path), _out(np.repeat(K[:1], num_frames, 0))


def spiral(w2c_keys, K_keys, num_frames: int, near: float | None = None, far: float | None = None,
           focus_depth: float | None = None, radii=None, rotations: float = 2.0,
           zrate: float = 0.5) -> tuple[Tensor, Tensor]:
    """LLFF's spiral (``render_path_spiral``) around the average camera, in OpenCV axes.

    The camera circles the average centre by ``radii`` (x, y, z in the average camera's axes;
    default LLFF's 90th percentile of the keys' offsets) while looking at a focus point
    ``focus_depth`` in front. Focus: given; else LLFF's ``1 / (0.25 / (0.9 near) + 0.75 / (5 far))``
    when near/far are known; else the look-at point's depth when the optical axes converge in
    front; else 5x the largest radius (1 with a single camera, whose radii default to 5% of
    the focus depth). K is the first key's. Returns ``(F, 4, 4)``, ``(F, 3, 3)``.
    """
    w2c, K = _check_keys(w2c_keys, K_keys)
    C_avg, fwd, up = _mean_frame(w2c)
    right = np.cross(-up, fwd)  # OpenCV x = y × z with y = -up
    axes = np.stack([right, -up, fwd])  # rows: average camera's x, y, z
    if radii is None:
        offsets = (poses.centres(w2c) - C_avg) @ axes.T
        rads = np.percentile(np.abs(offsets), 90, axis=0)
    else:
        rads = _np(radii).reshape(3)
    if focus_depth is None:
        if near is not None and far is not None:
            focus_depth = 1.0 / (0.25 / (0.9 * near) + 0.75 / (5.0 * far))
        elif rads.max() > 0:
            depth = float((_np(poses.look_at_point(w2c)) - C_avg) @ fwd)
            spread = float(rads.max())
            focus_depth = depth if 0 < depth < 1e3 * spread else 5.0 * spread
        else:  # one camera and no depth range: one unit ahead (about the normalized scene size)
            focus_depth = 1.0
    if rads.max() <= 0:
        rads = np.full(3, 0.05 * focus_depth)
    focus = C_avg + focus_depth * fwd
    theta = np.linspace(0.0, 2 * math.pi * rotations, num_frames, endpoint=False)
    # LLFF's offset [cos, -sin, -sin(zrate θ)] in OpenGL axes is [cos, sin, sin(zrate θ)] in OpenCV's.
    local = np.stack([np.cos(theta), np.sin(theta), np.sin(theta * zrate)], -1) * rads
    eyes = C_avg + local @ axes
    w2c_path = poses.look_at_w2c(eyes, np.broadcast_to(focus, eyes.shape), up)
    return _out(w2c_path), _out(np.repeat(K[:1], num_frames, 0))


# ----------------------------------------------------------------------------------------------
# choosing a trajectory

def classify_layout(w2c, object_min_angle: float = 45.0, forward_max_angle: float = 35.0) -> str:
    """``"object"``, ``"forward"`` or ``"walk"`` from the camera layout ``(N, 4, 4)``.

    - object: the optical axes span at least ``object_min_angle`` degrees (largest pairwise
      angle) and their look-at point lies in front of every camera, close to the axes (median
      off-axis distance under 0.3 of the depth): cameras around a thing.
    - forward: every axis within ``forward_max_angle`` of the mean and the cameras spread
      sideways more than along the view (LLFF-style handheld captures).
    - walk: anything else (the camera travels through the scene).
    """
    w2c = _np(w2c)
    if w2c.shape[0] < 2:
        return "forward"
    d = poses.forwards(w2c)
    C = poses.centres(w2c)
    pairwise = np.degrees(np.arccos(np.clip(d @ d.T, -1.0, 1.0))).max()
    if pairwise >= object_min_angle:
        x = _np(poses.look_at_point(w2c))
        along = np.einsum("ni,ni->n", x - C, d)
        off_axis = np.linalg.norm((x - C) - along[:, None] * d, axis=-1)
        # the axes must really meet there, not just pass near it (a walk round a block)
        if np.all(along > 0) and np.median(off_axis / along) < 0.3:
            return "object"
    C_avg, fwd, up = _mean_frame(w2c)
    from_mean = np.degrees(np.arccos(np.clip(d @ fwd, -1.0, 1.0))).max()
    offsets = C - C_avg
    along = np.ptp(offsets @ fwd)
    lateral = np.linalg.norm(offsets - (offsets @ fwd)[:, None] * fwd, axis=-1).max() * 2
    if from_mean <= forward_max_angle and along <= lateral:
        return "forward"
    return "walk"


def auto_trajectory(w2c_keys, K_keys, num_frames: int, layout: str | None = None,
                    near: float | None = None, far: float | None = None) -> tuple[Tensor, Tensor, str]:
    """Orbit for object captures, spiral for forward-facing ones, interpolation otherwise.

    ``layout`` overrides :func:`classify_layout`. Returns w2c ``(F, 4, 4)``, K ``(F, 3, 3)`` and
    the layout used.
    """
    layout = classify_layout(w2c_keys) if layout is None else layout
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "object":
        w2c, K = orbit(w2c_keys, K_keys, num_frames)
    elif layout == "forward":
        w2c, K = spiral(w2c_keys, K_keys, num_frames, near=near, far=far)
    else:
        w2c, K = interpolate(w2c_keys, K_keys, num_frames)
    return w2c, K, layout
