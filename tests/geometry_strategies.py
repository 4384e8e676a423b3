"""Hypothesis strategies for cameras and similarities, shared by the geometry tests."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation


@st.composite
def rotations(draw) -> np.ndarray:
    quat = draw(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4))
    q = np.asarray(quat, dtype=np.float64)
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


@st.composite
def w2c_matrices(draw, max_translation: float = 10.0) -> torch.Tensor:
    R = draw(rotations())
    t = np.asarray(draw(st.lists(st.floats(-max_translation, max_translation), min_size=3, max_size=3)))
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = t
    return torch.from_numpy(w2c)


@st.composite
def intrinsics(draw, width: int = 64, height: int = 48) -> torch.Tensor:
    # FOV from ~5° to ~150° and pixel aspect 0.25..4, the extremes the model must survive.
    fx = draw(st.floats(width / (2 * np.tan(np.deg2rad(75))), width / (2 * np.tan(np.deg2rad(2.5)))))
    aspect = draw(st.floats(0.25, 4.0))
    cx = draw(st.floats(0.2 * width, 0.8 * width))
    cy = draw(st.floats(0.2 * height, 0.8 * height))
    return torch.tensor([[fx, 0.0, cx], [0.0, fx * aspect, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
