"""Pose accuracy of a Scene against ground-truth cameras, after a similarity alignment.

SfM recovers poses up to a similarity, so the estimated camera centres are first aligned to
the true ones (Umeyama least squares, pycolmap's ``estimate_sim3d``), then each view's rotation
error (degrees) and centre error (relative to the true cameras' extent) are measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from pointweave import poses

__all__ = ["PoseAccuracy", "pose_accuracy", "rotation_angle_deg"]


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s) of ``(..., 3, 3)`` rotations in degrees (clipped, so never NaN)."""
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@dataclass
class PoseAccuracy:
    rotation_deg: np.ndarray      # (N,) per view
    center_rel: np.ndarray        # (N,) centre error / extent of the true centres
    extent: float                 # largest distance between true centres (ring diameter)
    scale: float                  # estimated -> true world scale

    @property
    def median_rotation_deg(self) -> float:
        return float(np.median(self.rotation_deg))

    @property
    def median_center_pct(self) -> float:
        return float(100.0 * np.median(self.center_rel))

    def to_dict(self) -> dict:
        return {"median_rotation_deg": round(self.median_rotation_deg, 4),
                "max_rotation_deg": round(float(self.rotation_deg.max()), 4),
                "median_center_error_pct_of_extent": round(self.median_center_pct, 4),
                "max_center_error_pct_of_extent": round(float(100.0 * self.center_rel.max()), 4),
                "extent": round(self.extent, 6), "num_views": int(len(self.rotation_deg))}


def pose_accuracy(w2c_est: np.ndarray, w2c_true: np.ndarray) -> PoseAccuracy:
    """Compare ``(N, 4, 4)`` estimated and true world-to-camera matrices of the same N views."""
    c_est = poses.centres(w2c_est)
    c_true = poses.centres(w2c_true)
    sim = pycolmap.estimate_sim3d(c_est, c_true)
    if sim is None:
        raise ValueError("could not align the camera centres (fewer than 3 distinct centres?)")
    M = np.asarray(sim.matrix())
    s = float(sim.scale)
    R_align = M[:3, :3] / s
    aligned = c_est @ M[:3, :3].T + M[:3, 3]
    extent = float(np.max(np.linalg.norm(c_true[:, None] - c_true[None], axis=-1)))
    # World change X_true = s R_a X_est + t: the camera rotation in the true world is R_est R_a^T.
    R_est_true = w2c_est[:, :3, :3] @ R_align.T
    rel = np.einsum("nij,nkj->nik", R_est_true, w2c_true[:, :3, :3])
    return PoseAccuracy(rotation_angle_deg(rel), np.linalg.norm(aligned - c_true, axis=-1) / extent, extent, s)
