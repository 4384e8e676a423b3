"""Sparse 3D points for Scenes whose cameras are known (transforms.json, LLFF, Middlebury, DTU, …).

Photo folders get their points from SfM; an import with known cameras has none, so its views
get no near/far (the model then spreads its depth candidates over the default 0.05–100 range
of the normalized frame) and nothing to check depth against. Here the known poses do the work
SfM would: SIFT features (OpenCV) per view at a bounded size, ratio-test matches between each
view and its nearest cameras, kept only when they agree with the epipolar geometry the known
poses imply (so no RANSAC is needed), triangulated by DLT and kept when they lie in front of
both cameras, reproject within ``max_reprojection_px`` and see a triangulation angle of at least
``min_angle_deg``. Tracks are not merged across pairs: each point is observed by its two views,
which is what per-view near/far and per-view depth checks need.

pycolmap's ``triangulate_points`` needs a database whose image and camera ids match a
hand-built reconstruction (rigs, frames and all in 4.x); for two-view points of known cameras
OpenCV does the same job in a page.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pointweave.scene import Scene
from pointweave.scene_points import POINTS_FILE, read_points_npz, write_points_npz

from .nearfar import NearFarConfig, near_far_for_views

__all__ = ["TriangulationConfig", "SparsePoints", "triangulate_known_poses", "fill_near_far", "POINTS_FILE"]


@dataclass
class TriangulationConfig:
    max_size: int = 1024  # long side features are extracted at
    max_features: int = 4096
    neighbours: int = 4  # each view is matched with its nearest cameras (by centre distance)
    ratio: float = 0.8
    max_epipolar_px: float = 2.0
    max_reprojection_px: float = 2.0
    min_angle_deg: float = 1.0


@dataclass
class SparsePoints:
    """``xyz`` ``(P, 3)`` world points; ``observed[v]`` indices into ``xyz`` of the points view v sees."""

    xyz: np.ndarray
    observed: list[np.ndarray] = field(default_factory=list)

    def visible(self, view: int) -> np.ndarray:
        return self.xyz[self.observed[view]]

    def save(self, path) -> None:
        write_points_npz(path, self.xyz, self.observed)

    @classmethod
    def load(cls, path) -> SparsePoints:
        return cls(*read_points_npz(Path(path)))


def _features(scene: Scene, i: int, cfg: TriangulationConfig, sift) -> tuple[np.ndarray, np.ndarray]:
    image = scene.load_image(i)
    gray = cv2.cvtColor((np.clip(image, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    s = min(1.0, cfg.max_size / max(h, w))
    if s < 1.0:
        gray = cv2.resize(gray, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    keypoints, desc = sift.detectAndCompute(gray, None)
    if desc is None or not keypoints:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    # keypoint coordinates back in the view's own pixels (centre-of-pixel at +0.5 both ways)
    uv = (np.array([k.pt for k in keypoints], dtype=np.float64) + 0.5) / s
    return uv, desc


def _fundamental(K1, w2c1, K2, w2c2) -> np.ndarray:
    rel = w2c2 @ np.linalg.inv(w2c1)
    R, t = rel[:3, :3], rel[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K2).T @ tx @ R @ np.linalg.inv(K1)


def _epipolar_px(F, uv1, uv2) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance in pixels."""
    x1 = np.c_[uv1, np.ones(len(uv1))]
    x2 = np.c_[uv2, np.ones(len(uv2))]
    l2 = x1 @ F.T
    l1 = x2 @ F
    num = np.abs(np.sum(x2 * l2, axis=1))
    return 0.5 * (num / np.hypot(l2[:, 0], l2[:, 1]).clip(1e-12) + num / np.hypot(l1[:, 0], l1[:, 1]).clip(1e-12))


def _triangulate_pair(K1, w2c1, K2, w2c2, uv1, uv2, cfg: TriangulationConfig) -> tuple[np.ndarray, np.ndarray]:
    P1, P2 = K1 @ w2c1[:3], K2 @ w2c2[:3]
    # OpenCV's pixel origin is the corner of the first pixel's centre: shift by the half pixel
    X = cv2.triangulatePoints(P1, P2, (uv1 - 0.5).T, (uv2 - 0.5).T)
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = (X[:3] / X[3]).T
    keep = np.isfinite(xyz).all(axis=1)
    for K, w2c, uv in ((K1, w2c1, uv1), (K2, w2c2, uv2)):
        cam = xyz @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = (cam @ K.T)[:, :2] / z[:, None] + 0.5
        keep &= (z > 0) & (np.linalg.norm(proj - uv, axis=1) <= cfg.max_reprojection_px)
    c1, c2 = np.linalg.inv(w2c1)[:3, 3], np.linalg.inv(w2c2)[:3, 3]
    r1, r2 = xyz - c1, xyz - c2
    cos = np.sum(r1 * r2, axis=1) / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1)).clip(1e-30)
    keep &= cos <= np.cos(np.radians(cfg.min_angle_deg))
    return xyz, keep


def _pairs(centers: np.ndarray, neighbours: int) -> list[tuple[int, int]]:
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for i in range(len(centers)):
        for j in np.argsort(dist[i])[:neighbours]:
            if np.isfinite(dist[i, j]):
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def triangulate_known_poses(scene: Scene, config: TriangulationConfig | None = None,
                            progress: bool = True) -> SparsePoints:
    """Two-view SIFT points of a Scene with known cameras (see the module docstring)."""
    cfg = config or TriangulationConfig()
    sift = cv2.SIFT_create(nfeatures=cfg.max_features)
    views = scene.views
    feats = [_features(scene, i, cfg, sift) for i in tqdm(range(len(views)), desc="features", unit="img",
                                                           disable=not progress, leave=False)]
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    xyz_all: list[np.ndarray] = []
    observed: list[list[np.ndarray]] = [[] for _ in views]
    count = 0
    for i, j in tqdm(_pairs(scene.centers(), cfg.neighbours), desc="triangulate", unit="pair",
                     disable=not progress, leave=False):
        (uv1, d1), (uv2, d2) = feats[i], feats[j]
        if len(d1) < 2 or len(d2) < 2:
            continue
        knn = matcher.knnMatch(d1, d2, k=2)
        good = [m[0] for m in knn if len(m) == 2 and m[0].distance < cfg.ratio * m[1].distance]
        if not good:
            continue
        a = uv1[[m.queryIdx for m in good]]
        b = uv2[[m.trainIdx for m in good]]
        vi, vj = views[i], views[j]
        F = _fundamental(vi.K, vi.w2c, vj.K, vj.w2c)
        ok = _epipolar_px(F, a, b) <= cfg.max_epipolar_px
        if not ok.any():
            continue
        xyz, keep = _triangulate_pair(vi.K, vi.w2c, vj.K, vj.w2c, a[ok], b[ok], cfg)
        xyz = xyz[keep]
        ids = np.arange(count, count + len(xyz))
        count += len(xyz)
        xyz_all.append(xyz)
        observed[i].append(ids)
        observed[j].append(ids)
    xyz = np.concatenate(xyz_all) if xyz_all else np.zeros((0, 3))
    return SparsePoints(xyz, [np.concatenate(o) if o else np.zeros(0, np.int64) for o in observed])


def fill_near_far(scene: Scene, points: SparsePoints, config: NearFarConfig | None = None,
                  replace: bool = False) -> int:
    """Set near/far of the views that have none from the points they observe; returns how many were set.

    With ``replace``, bounds a view already has (e.g. a dataset's bounding box) are replaced too, but
    only where the view itself sees at least ``config.min_points`` points.
    """
    config = config or NearFarConfig()
    visible = [points.visible(v) for v in range(len(scene.views))]
    bounds = near_far_for_views(scene.w2c_array(), visible, config)
    filled = 0
    for view, nf, seen in zip(scene.views, bounds, visible, strict=True):
        missing = view.near is None or view.far is None
        if nf is not None and (missing or (replace and len(seen) >= config.min_points)):
            view.near, view.far = nf
            filled += 1
    return filled
