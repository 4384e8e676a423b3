"""`--trajectory auto` stays where the photos are: synthetic arcs, every real set, the support measure."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import shared_set
from hypothesis import given
from hypothesis import strategies as st

from pipelines.render.auto_path import auto_path, azimuth_gap_deg, path_order, supported_run
from pipelines.render.support import MAX_ANGLE_DEG, MAX_SPACINGS, capture_geometry, frame_support, support_image
from pointweave.poses import look_at_w2c

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from path_coverage import synthetic_arc  # noqa: E402

REAL_SETS = ["middlebury_templeRing", "middlebury_templeSparseRing", "fox", "llff_fern", "sacre_coeur/mapping"]


@pytest.mark.parametrize("degrees, kind", [(90, "path"), (180, "path"), (360, "orbit")])
def test_synthetic_arcs_stay_supported_and_orbit_only_all_round(degrees, kind):
    w2c, K = synthetic_arc(degrees)
    path, path_K, chosen, support = auto_path(w2c, K, 120)
    assert chosen == kind
    assert path.shape == (120, 4, 4) and path_K.shape == (120, 3, 3) and torch.isfinite(path).all()
    assert support.p95_distance_spacings <= MAX_SPACINGS and support.p95_angle_deg <= MAX_ANGLE_DEG
    # the support figure is recomputed independently from the returned cameras
    again = frame_support(path, capture_geometry(w2c))
    assert np.allclose(again.distance_spacings, support.distance_spacings)


def test_an_arc_path_reaches_both_ends_of_the_capture():
    w2c, K = synthetic_arc(180)
    path, _, _, _ = auto_path(w2c, K, 60)
    centres = -np.einsum("nji,nj->ni", path[:, :3, :3].numpy(), path[:, :3, 3].numpy())
    capture = capture_geometry(w2c)
    first, last = capture.centres[0], capture.centres[-1]
    assert np.linalg.norm(centres - first, axis=-1).min() < 0.6 * capture.spacing
    assert np.linalg.norm(centres - last, axis=-1).min() < 0.6 * capture.spacing


def test_a_line_capture_gets_a_dolly():
    eyes = np.stack([np.linspace(0, 4, 9), np.zeros(9), np.zeros(9)], -1)
    w2c = look_at_w2c(eyes, eyes + np.array([0.0, 0.0, 5.0]), np.array([0.0, -1.0, 0.0]))
    K = torch.eye(3, dtype=torch.float64) * 100
    path, _, kind, support = auto_path(w2c, K, 40)
    assert kind == "dolly" and support.supported
    forward = path[:, 2, :3].numpy()
    assert np.allclose(forward, forward[0], atol=1e-9)  # a dolly does not turn


def test_a_capture_with_a_jump_is_flown_on_its_larger_part():
    # two clusters of cameras far apart: flying across the gap would leave the photos
    a = np.stack([np.linspace(0, 1, 8), np.zeros(8), np.zeros(8)], -1)
    b = np.stack([np.linspace(20, 20.4, 4), np.zeros(4), np.zeros(4)], -1)
    eyes = np.concatenate([a, b])
    w2c = look_at_w2c(eyes, eyes + np.array([0.0, 0.3, 5.0]) + np.random.default_rng(0).normal(0, 0.05, eyes.shape),
                      np.array([0.0, -1.0, 0.0]))
    K = torch.eye(3, dtype=torch.float64) * 100
    path, _, kind, support = auto_path(w2c, K, 60)
    assert support.supported, support.summary()
    assert supported_run(eyes, capture_geometry(w2c).spacing) == (0, 7)


def test_unordered_cameras_are_put_in_path_order():
    w2c, _ = synthetic_arc(180)
    shuffled = w2c[torch.from_numpy(np.random.default_rng(3).permutation(len(w2c)))]
    order = path_order(shuffled)
    centres = -np.einsum("nji,nj->ni", shuffled[:, :3, :3].numpy(), shuffled[:, :3, 3].numpy())[order]
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=-1)
    assert steps.max() < 2.5 * capture_geometry(shuffled).spacing  # no jump back and forth


@given(st.floats(90, 359), st.integers(12, 40))
def test_azimuth_gap_of_an_arc(degrees, n):
    w2c, _ = synthetic_arc(degrees, n=n)
    expected = max(360 - degrees, degrees / (n - 1))  # the open end, or the step between cameras
    assert azimuth_gap_deg(w2c) == pytest.approx(expected, abs=5.0)  # radius and height jitter move the centre


@given(st.floats(1e-4, 1e4), st.floats(-1e3, 1e3))
def test_support_is_scale_and_translation_invariant(scale, shift_in_scene_units):
    shift = shift_in_scene_units * scale
    w2c, K = synthetic_arc(120)
    path, _, _, support = auto_path(w2c, K, 30)

    def moved(m: torch.Tensor) -> torch.Tensor:  # world scaled by `scale` and shifted by `shift`
        out = m.clone()
        R, t = m[:, :3, :3], m[:, :3, 3]
        centres = -torch.einsum("nji,nj->ni", R, t) * scale + shift
        out[:, :3, 3] = -torch.einsum("nij,nj->ni", R, centres)
        return out

    again = frame_support(moved(path), capture_geometry(moved(w2c)))
    assert np.allclose(again.distance_spacings, support.distance_spacings, rtol=1e-6, atol=1e-6)
    assert np.allclose(again.angle_deg, support.angle_deg, atol=1e-6)


def test_support_image_draws_something():
    w2c, K = synthetic_arc(180)
    path, _, _, support = auto_path(w2c, K, 30)
    img = support_image(capture_geometry(w2c), path, support)
    assert img.shape == (640, 640, 3) and img.dtype == np.uint8
    assert (img < 250).any(axis=-1).mean() > 0.002  # cameras, path and legend are drawn


@pytest.fixture(scope="module")
def real_cameras(tmp_path_factory):
    from ingest import ingest_any
    from ingest.photos import SfMConfig

    out = {}
    for name in REAL_SETS:
        src = shared_set(name)
        scene, _ = ingest_any(src, tmp_path_factory.mktemp("scene") / "s", sfm=SfMConfig(progress=False, seed=0,
                                                                                            num_threads=1),
                              overwrite=True)
        out[name] = (torch.from_numpy(scene.w2c_array()), torch.from_numpy(scene.K_array()))
    return out


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.parametrize("name", REAL_SETS)
def test_auto_stays_supported_on_every_real_set(real_cameras, name):
    w2c, K = real_cameras[name]
    _, _, kind, support = auto_path(w2c, K, 120)
    assert support.p95_distance_spacings <= MAX_SPACINGS, (kind, support.summary())
    assert support.p95_angle_deg <= MAX_ANGLE_DEG, (kind, support.summary())
    if name.startswith("middlebury"):  # rings all the way round an object
        assert kind == "orbit"
    else:
        assert kind.startswith("path")
    assert math.isfinite(support.p95_distance_spacings)


@given(st.integers(2, 400))
def test_eased_positions_start_and_stop_gently(frames):
    from pipelines.render.auto_path import eased_positions

    u = eased_positions(frames)
    assert u[0] == 0.0 and u[-1] == pytest.approx(1.0) and np.all(np.diff(u) >= 0)
    if frames >= 20:
        steps = np.diff(u)
        assert steps[0] < 0.5 * steps[len(steps) // 2] and steps[-1] < 0.5 * steps[len(steps) // 2]
        assert steps.max() < 1.25 / (frames - 1)  # the middle is barely faster than a uniform move


def test_an_eased_path_never_repeats_a_frame():
    w2c, K = synthetic_arc(180)
    path, _, _, _ = auto_path(w2c, K, 90)
    centres = -np.einsum("nji,nj->ni", path[:, :3, :3].numpy(), path[:, :3, 3].numpy())
    assert np.linalg.norm(np.diff(centres, axis=0), axis=-1).min() > 0
