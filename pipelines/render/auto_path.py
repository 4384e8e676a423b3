"""``--trajectory auto``: a path chosen from the capture's real coverage, never one that leaves the photos.

The candidates, in the order they are tried (each kept only when :mod:`pipelines.render.support` calls it
supported: p95 distance to the nearest photo within 1.5 capture spacings, p95 viewing-direction
difference within 30°):

- **dolly** for a capture whose centres lie on a line and whose cameras all look one way: a
  straight move along the line, a little beyond both ends, with the cameras' mean orientation;
- **orbit** only when the cameras see the look-at point from nearly every side (no azimuth gap
  larger than :data:`ORBIT_MAX_GAP_DEG`); radius and height follow the cameras round the circle
  (a low-order Fourier fit), so a ring that is not a perfect circle is still followed;
- **path** (everything else, and the fallback): a smooth path through the capture cameras in
  capture order (azimuth order for an arc round an object), smoothed over neighbouring cameras
  (hand-held jitter is not worth reproducing) and extended a quarter spacing beyond both ends.

Cameras are OpenCV w2c ``(N, 4, 4)`` and pixel K ``(N, 3, 3)`` in one frame; outputs float64 tensors.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from pipelines.render.support import MAX_SPACINGS, FrameSupport, capture_geometry, frame_support
from pipelines.render.trajectories import capture_order, classify_layout, interpolate
from pointweave import poses
from pointweave.poses import as_numpy as _np
from pointweave.poses import as_tensor as _out

__all__ = ["ORBIT_MAX_GAP_DEG", "auto_path", "azimuth_gap_deg", "dolly", "coverage_orbit", "path_through"]

ORBIT_MAX_GAP_DEG = 45.0  # coverage of at least 315° of the circle counts as "all the way round"
LINE_MAX_RATIO = 0.1  # second / first singular value of the centres below this: a line
EXTEND_SPACINGS = 0.25  # "gently beyond" the first and last photo (0.5 showed empty borders on sparse captures)
MAX_PATH_KEYS = 16
EASE_FRACTION = 0.1  # open paths speed up over the first and slow down over the last tenth
DENSE = 16  # open paths are sampled this much finer before easing picks the frames


def eased_positions(frames: int, ramp: float = EASE_FRACTION) -> np.ndarray:
    """``(frames,)`` positions in [0, 1] of a move that starts and stops gently: the speed rises
    from a fifth of full speed as half a cosine over the first ``ramp`` of the frames, stays
    constant, and falls the same way at the end (an open path; loops keep a constant speed)."""
    if frames < 2:
        return np.zeros(max(frames, 0))
    t = np.linspace(0.0, 1.0, frames)
    r = max(min(ramp, 0.5), 1e-6)
    floor = 0.2  # never quite at rest: a standing start repeats the first frame
    speed = np.ones_like(t)
    speed = np.where(t < r, floor + (1 - floor) * 0.5 * (1 - np.cos(np.pi * t / r)), speed)
    speed = np.where(t > 1 - r, floor + (1 - floor) * 0.5 * (1 - np.cos(np.pi * (1 - t) / r)), speed)
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]))])
    if dist[-1] <= 0:  # two frames: both ends of the ramp
        return t
    return dist / dist[-1]


def _median_K(K: np.ndarray, frames: int) -> np.ndarray:
    return np.repeat(np.median(K, axis=0)[None], frames, 0)


def ring_up(w2c: np.ndarray) -> np.ndarray:
    """The axis of a ring of cameras: the normal of the plane their centres span when they span
    one (third singular value under a quarter of the second), signed like the cameras' mean up;
    else :func:`~pointweave.poses.world_up` (camera x axes are horizontal)."""
    C = poses.centres(w2c)
    up = poses.world_up(w2c)
    if len(C) >= 3:
        sv, vt = np.linalg.svd(C - C.mean(0))[1:]
        if sv[1] > 0 and sv[2] < 0.25 * sv[1]:
            normal = vt[2]
            mean_up = -w2c[:, 1, :3].sum(0)
            up = normal if normal @ mean_up >= 0 else -normal
    return up / np.linalg.norm(up)


def _ring_frame(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Look-at centre, up, two horizontal axes ``a, b`` and each camera's azimuth (radians)."""
    centre = poses.look_at_point(w2c)
    up = ring_up(w2c)
    offsets = poses.centres(w2c) - centre
    horizontal = offsets - (offsets @ up)[:, None] * up
    a = horizontal.mean(0) if np.linalg.norm(horizontal.mean(0)) > 1e-9 else horizontal[0]
    if np.linalg.norm(a) < 1e-9:
        a = np.cross(up, [1.0, 0.0, 0.0])
    a = a / np.linalg.norm(a)
    b = np.cross(up, a)
    azimuth = np.arctan2(horizontal @ b, horizontal @ a)
    return centre, up, np.stack([a, b]), azimuth


def azimuth_gap_deg(w2c) -> float:
    """The largest gap (degrees) between the cameras' azimuths round their look-at point."""
    w2c = _np(w2c)
    if len(w2c) < 2:
        return 360.0
    _, _, _, az = _ring_frame(w2c)
    az = np.sort(np.mod(az, 2 * math.pi))
    gaps = np.diff(np.concatenate([az, az[:1] + 2 * math.pi]))
    return float(np.degrees(gaps.max()))


def coverage_orbit(w2c_keys, K_keys, frames: int, harmonics: int = 2) -> tuple[Tensor, Tensor]:
    """A loop round the look-at point whose radius and height follow the cameras' (a Fourier fit
    of ``harmonics`` orders in azimuth); every frame looks at the point. Starts at the first camera's
    azimuth, turns the way the capture does, and stops one step short of closing the loop."""
    w2c, K = _np(w2c_keys), _np(K_keys)
    centre, up, (a, b), az = _ring_frame(w2c)
    offsets = poses.centres(w2c) - centre
    height = offsets @ up
    radius = np.linalg.norm(offsets - height[:, None] * up, axis=-1)
    order = min(harmonics, max(0, (len(az) - 1) // 2))

    def design(theta: np.ndarray) -> np.ndarray:
        cols = [np.ones_like(theta)]
        for k in range(1, order + 1):
            cols += [np.cos(k * theta), np.sin(k * theta)]
        return np.stack(cols, -1)

    coef_r, *_ = np.linalg.lstsq(design(az), radius, rcond=None)
    coef_h, *_ = np.linalg.lstsq(design(az), height, rcond=None)
    unwrapped = np.unwrap(az)
    direction = 1.0 if np.sum(np.diff(unwrapped)) >= 0 else -1.0
    theta = az[0] + direction * np.linspace(0.0, 2 * math.pi, frames, endpoint=False)
    r = np.maximum(design(theta) @ coef_r, 1e-6)
    h = design(theta) @ coef_h
    eyes = centre + r[:, None] * (np.cos(theta)[:, None] * a + np.sin(theta)[:, None] * b) + h[:, None] * up
    return _out(poses.look_at_w2c(eyes, np.broadcast_to(centre, eyes.shape), up)), _out(_median_K(K, frames))


def dolly(w2c_keys, K_keys, frames: int, spacing: float) -> tuple[Tensor, Tensor]:
    """A straight move along the centres' principal line, :data:`EXTEND_SPACINGS` beyond both ends,
    in the cameras' mean orientation; moves the way the capture moved."""
    w2c, K = _np(w2c_keys), _np(K_keys)
    C = poses.centres(w2c)
    mean = C.mean(0)
    _, _, vt = np.linalg.svd(C - mean)
    axis = vt[0]
    s = (C - mean) @ axis
    if s[-1] < s[0]:
        axis, s = -axis, -s
    lo, hi = s.min() - EXTEND_SPACINGS * spacing, s.max() + EXTEND_SPACINGS * spacing
    ts = lo + (hi - lo) * eased_positions(frames)
    R = Rotation.from_matrix(w2c[:, :3, :3]).mean().as_matrix()
    return _out(poses.w2c_from(np.repeat(R[None], frames, 0), mean + ts[:, None] * axis)), _out(_median_K(K, frames))


def _pose_distance(w2c: np.ndarray) -> np.ndarray:
    """``(N, N)`` pose distance: centre distance plus rotation angle, a 180° turn counting like the
    whole capture extent (so pure rotations still order)."""
    C = poses.centres(w2c)
    extent = max(float(np.linalg.norm(C - C.mean(0), axis=-1).max()) * 2, 1e-9)
    R = Rotation.from_matrix(w2c[:, :3, :3])
    angle = np.stack([(R * R[i].inv()).magnitude() for i in range(len(w2c))])
    return np.linalg.norm(C[:, None] - C[None], axis=-1) + angle / math.pi * extent


def _length(order: np.ndarray, dist: np.ndarray) -> float:
    return float(dist[order[:-1], order[1:]].sum())


def _two_opt(order: np.ndarray, dist: np.ndarray, passes: int = 4) -> np.ndarray:
    """Shorten an open path by reversing segments while that helps (2-opt)."""
    order = order.copy()
    n = len(order)
    for _ in range(passes):
        improved = False
        for i in range(0, n - 2):
            a, b = order[i], order[i + 1]
            j = np.arange(i + 2, n)
            c, d = order[j], np.append(order[j[:-1] + 1], -1)
            after = dist[a, c] + np.where(d >= 0, dist[b, np.maximum(d, 0)], 0.0)
            before = dist[a, b] + np.where(d >= 0, dist[c, np.maximum(d, 0)], 0.0)
            gain = before - after
            k = int(np.argmax(gain))
            if gain[k] > 1e-12:
                order[i + 1: j[k] + 1] = order[i + 1: j[k] + 1][::-1]
                improved = True
        if not improved:
            break
    return order


def path_order(w2c) -> np.ndarray:
    """The order to fly through cameras ``(N, 4, 4)``: the given (capture) order unless another
    is clearly shorter in pose distance: a nearest-neighbour chain shortened by 2-opt (unordered
    photo folders, shuffled dataset files) or the azimuth order round an object."""
    w2c = _np(w2c)
    n = len(w2c)
    if n < 3:
        return np.arange(n)
    dist = _pose_distance(w2c)
    candidates = [np.arange(n), _two_opt(capture_order(w2c).numpy(), dist)]
    if classify_layout(w2c) == "object":
        _, _, _, az = _ring_frame(w2c)
        az = np.mod(az, 2 * math.pi)
        srt = np.sort(az)
        gap_after = int(np.argmax(np.diff(np.concatenate([srt, srt[:1] + 2 * math.pi]))))
        cut = srt[(gap_after + 1) % n]  # begin after the largest gap, so an arc is not split
        candidates.append(np.argsort(np.mod(az - cut, 2 * math.pi)))
    lengths = [_length(o, dist) for o in candidates]
    best = int(np.argmin(lengths))
    order = candidates[0] if lengths[0] <= 1.1 * lengths[best] else candidates[best]
    return order if order[0] <= order[-1] else order[::-1]


def supported_run(centres: np.ndarray, spacing: float, max_fraction: float = 0.03) -> tuple[int, int]:
    """The longest run ``[i, j]`` of ordered camera centres ``(N, 3)`` that a path can fly
    without leaving the photos: on the polyline through the run, at most ``max_fraction`` of the
    length may lie farther than :data:`~pipelines.render.support.MAX_SPACINGS` spacings from both ends
    of its segment. A capture with a jump (two sweeps of a video, two clusters of tourist
    photos) is flown on its larger part instead of across the empty space between them."""
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=-1)
    if len(steps) == 0:
        return 0, len(centres) - 1
    off = np.maximum(0.0, steps - 2 * MAX_SPACINGS * spacing)
    cum_len = np.concatenate([[0.0], np.cumsum(steps)])
    cum_off = np.concatenate([[0.0], np.cumsum(off)])
    best, best_key = (0, 0), (-1, -1.0)
    n = len(centres)
    for i in range(n):
        j = np.arange(i + 1, n)
        length = cum_len[j] - cum_len[i]
        ok = (cum_off[j] - cum_off[i]) <= max_fraction * np.maximum(length, 1e-12)
        if not ok.any():
            continue
        k = int(j[ok].max())
        key = (k - i, float(cum_len[k] - cum_len[i]))
        if key > best_key:
            best, best_key = (i, k), key
    return best


def _smooth(w2c: np.ndarray, sigma_keys: float) -> np.ndarray:
    """Gaussian smoothing of ordered cameras over ``sigma_keys`` neighbours: centres averaged,
    rotations by their (weighted) chordal mean; the ends are kept where they are."""
    n = len(w2c)
    if n < 3 or sigma_keys <= 0:
        return w2c.copy()
    idx = np.arange(n, dtype=np.float64)
    C = poses.centres(w2c)
    R = Rotation.from_matrix(w2c[:, :3, :3])
    out_R, out_C = [], []
    for i in range(n):
        # shrink the window near the ends so the first and last cameras stay put
        s = min(sigma_keys, i, n - 1 - i) if 0 < i < n - 1 else 0.0
        if s <= 0:
            out_R.append(R[i].as_matrix())
            out_C.append(C[i])
            continue
        w = np.exp(-0.5 * ((idx - i) / s) ** 2)
        w[w < 1e-3] = 0.0
        w /= w.sum()
        out_C.append(w @ C)
        out_R.append(R.mean(weights=w).as_matrix())
    return poses.w2c_from(np.stack(out_R), np.stack(out_C))


def path_through(w2c_keys, K_keys, frames: int, spacing: float, order: np.ndarray | None = None,
                 extend: float = EXTEND_SPACINGS, max_fraction: float | None = None) -> tuple[Tensor, Tensor]:
    """A smooth path through the cameras in ``order`` (default :func:`path_order`), extended
    ``extend`` spacings beyond both ends along the path's end directions. With ``max_fraction``
    only the :func:`supported_run` of the ordered cameras is flown."""
    w2c, K = _np(w2c_keys), _np(K_keys)
    order = path_order(w2c) if order is None else np.asarray(order)
    w2c, K = w2c[order], K[order]
    if max_fraction is not None:
        first, last = supported_run(poses.centres(w2c), spacing, max_fraction)
        w2c, K = w2c[first:last + 1], K[first:last + 1]
    n = len(w2c)
    if n == 1:
        return _out(np.repeat(w2c, frames, 0)), _out(np.repeat(K, frames, 0))
    smooth = _smooth(w2c, sigma_keys=max(0.0, n / (2.0 * MAX_PATH_KEYS)))
    C = poses.centres(smooth)
    ends = []
    for end, inner in ((0, min(1, n - 1)), (n - 1, max(n - 2, 0))):
        direction = C[end] - C[inner]
        norm = np.linalg.norm(direction)
        if norm < 1e-12 or extend <= 0:
            ends.append(None)
            continue
        ext = smooth[end].copy()
        ext[:3, 3] = -ext[:3, :3] @ (C[end] + direction / norm * extend * spacing)
        ends.append(ext)
    keys_idx = np.unique(np.round(np.linspace(0, n - 1, min(n, MAX_PATH_KEYS))).astype(np.int64))
    keys = [smooth[i] for i in keys_idx]
    keys_K = [K[i] for i in keys_idx]
    if ends[0] is not None:
        keys.insert(0, ends[0])
        keys_K.insert(0, K[0])
    if ends[1] is not None:
        keys.append(ends[1])
        keys_K.append(K[-1])
    keys_arr = np.stack(keys)
    dense = max(frames, len(keys_arr)) * DENSE
    out_w2c, out_K = interpolate(keys_arr, np.stack(keys_K), dense)
    pick = np.round(eased_positions(frames) * (dense - 1)).astype(np.int64)
    return out_w2c[pick], out_K[pick]


def _is_line(w2c: np.ndarray) -> bool:
    C = poses.centres(w2c)
    if len(C) < 3:
        return False
    sv = np.linalg.svd(C - C.mean(0), compute_uv=False)
    return sv[0] > 0 and sv[1] / sv[0] < LINE_MAX_RATIO


def auto_path(w2c_keys, K_keys, frames: int) -> tuple[Tensor, Tensor, str, FrameSupport]:
    """The ``auto`` trajectory (see the module docstring) for capture cameras ``(N, 4, 4)`` in
    capture order. Returns w2c ``(F, 4, 4)``, K ``(F, 3, 3)``, the kind chosen (``dolly``,
    ``orbit`` or ``path``) and its :class:`~pipelines.render.support.FrameSupport`."""
    w2c, K = _np(w2c_keys), _np(K_keys)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (len(w2c), 3, 3)).copy()
    capture = capture_geometry(w2c)
    candidates: list[str] = []
    if len(w2c) >= 3:
        if _is_line(w2c):
            candidates.append("dolly")
        if classify_layout(w2c) == "object" and azimuth_gap_deg(w2c) <= ORBIT_MAX_GAP_DEG:
            candidates.append("orbit")
    for kind in candidates:
        try:
            if kind == "dolly":
                out_w2c, out_K = dolly(w2c, K, frames, capture.spacing)
            else:
                out_w2c, out_K = coverage_orbit(w2c, K, frames)
        except (ValueError, np.linalg.LinAlgError):
            continue
        support = frame_support(out_w2c, capture)
        if support.supported and torch.isfinite(out_w2c).all():
            return out_w2c, out_K, kind, support
    order = path_order(w2c)
    best = None
    for max_fraction in (None, 0.03, 0.01, 0.0):  # all the photos if that stays supported, else less
        out_w2c, out_K = path_through(w2c, K, frames, capture.spacing, order=order, max_fraction=max_fraction)
        support = frame_support(out_w2c, capture)
        if best is None or (support.p95_distance_spacings, support.p95_angle_deg) < \
                (best[2].p95_distance_spacings, best[2].p95_angle_deg):
            best = (out_w2c, out_K, support)
        if support.supported:
            return out_w2c, out_K, "path" if max_fraction is None else "path:part", support
    return best[0], best[1], "path:part", best[2]
