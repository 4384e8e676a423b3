"""pointweave/capture_gaps.py: nearest-neighbour angles, the spanning-tree gaps and the photos that close them;
the line in the ingest report and the fly-through; benchmarks/angle_curve.py's triplets and angles."""

from __future__ import annotations

import argparse
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
from geometry_strategies import w2c_matrices
from hypothesis import given
from hypothesis import strategies as st
from scipy.sparse.csgraph import minimum_spanning_tree

from ingest.report import IngestReport
from pipelines.cli.flythrough import capture_note
from pipelines.render.config import FlythroughConfig
from pipelines.render.report import capture_gap_line
from pointweave.capture_gaps import (
    WELL_RENDERED_GAP_DEG,
    angle_matrix,
    capture_gaps,
    gaps_from_poses,
    pair_angle,
    photos_to_split,
    scene_depths,
    spanning_gaps,
)
from pointweave.scene import Scene, View
from pointweave.scene_points import write_points_npz
from synth.cameras import look_at

_SCRIPT = Path(__file__).parents[2] / "benchmarks" / "angle_curve.py"
_SPEC = importlib.util.spec_from_file_location("angle_curve", _SCRIPT)
angle_curve = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(angle_curve)

K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])


def ring(degrees, radius: float = 3.0, height: float = 0.0) -> np.ndarray:
    """``(V, 4, 4)`` cameras on a circle of ``radius`` at angles ``degrees`` round it, looking at its centre."""
    out = []
    for a in np.radians(np.asarray(degrees, np.float64)):
        eye = np.array([radius * math.cos(a), height, radius * math.sin(a)])
        out.append(look_at(eye, np.array([0.0, height, 0.0])))
    return np.stack(out)


def ring_scene(root: Path, n: int, radius: float = 3.0) -> Scene:
    """A saved Scene of ``n`` cameras evenly round a ring (near/far about the centre; no images)."""
    views = [View(f"v{i:03d}", f"images/v{i:03d}.png", 64, 48, K, w2c, radius / 2, radius * 2)
             for i, w2c in enumerate(ring(np.arange(n) * 360.0 / n, radius))]
    scene = Scene(root, views, {"importer": "test"})
    scene.save()
    return scene


# ------------------------------------------------------------------------------------------ the geometry

@given(n=st.integers(2, 90), radius=st.floats(1e-3, 1e3), phase=st.floats(0, 360), depth=st.booleans())
def test_n_cameras_on_a_ring_are_360_over_n_apart(n, radius, phase, depth):
    w2c = ring(phase + np.arange(n) * 360.0 / n, radius)
    gaps = gaps_from_poses(w2c, np.full(n, radius) if depth else None)
    expected = 360.0 / n if n > 2 else 180.0
    np.testing.assert_allclose(gaps.nearest_deg, expected, rtol=1e-6, atol=1e-6)
    assert gaps.median_deg == pytest.approx(expected, rel=1e-6) and gaps.widest_deg == pytest.approx(expected, 1e-6)
    assert len(gaps.gaps) == (n - 1 if expected > WELL_RENDERED_GAP_DEG * (1 + 1e-6) else 0)


def test_the_angle_is_seen_from_the_content_not_between_the_axes():
    # two cameras side by side, both looking straight ahead at a wall 10 units away: parallel axes (0°),
    # but 1 unit apart they subtend 2 atan(0.5 / 10) at what they look at
    a, b = look_at(np.array([-0.5, 0, 0]), np.array([-0.5, 0, 10])), look_at(np.array([0.5, 0, 0]),
                                                                               np.array([0.5, 0, 10]))
    w2c = np.stack([a, b])
    assert pair_angle(w2c, np.array([10.0, 10.0]), 0, 1) == pytest.approx(math.degrees(2 * math.atan(0.05)))
    assert pair_angle(w2c, None, 0, 1) == pytest.approx(0.0, abs=1e-9)  # unknown depth: the axes
    assert pair_angle(w2c, np.array([10.0, np.nan]), 0, 1) == pytest.approx(0.0, abs=1e-9)


def test_one_camera_gives_no_angles_and_a_plain_line():
    gaps = gaps_from_poses(ring([0.0]), np.array([3.0]))
    assert gaps.nearest_deg == () and gaps.median_deg is None and gaps.widest_deg is None
    assert gaps.extra_photos == 0 and not gaps.exceeds and gaps.gaps == ()
    assert "no neighbour" in gaps.describe() and "\n" not in gaps.describe()


@pytest.mark.parametrize("turn", [0.0, 40.0])
def test_coincident_cameras_are_0_degrees_apart_without_nan(turn):
    # the same place; the same view, or turned (rotation only: no parallax, nothing more photos there add)
    a = look_at(np.zeros(3), np.array([0.0, 0, 5]))
    b = look_at(np.zeros(3), np.array([5 * math.sin(math.radians(turn)), 0, 5 * math.cos(math.radians(turn))]))
    for depths in (np.array([5.0, 5.0]), None):
        gaps = gaps_from_poses(np.stack([a, b]), depths)
        assert all(math.isfinite(x) for x in gaps.nearest_deg)
        expected = 0.0 if depths is not None else turn
        np.testing.assert_allclose(gaps.nearest_deg, expected, atol=1e-9)
    same = gaps_from_poses(np.stack([a, a, a]), np.array([5.0, 5.0, 5.0]))
    assert same.nearest_deg == (0.0, 0.0, 0.0) and same.extra_photos == 0 and not np.isnan(angle_matrix(
        np.stack([a, a]), np.array([5.0, 5.0]))).any()


@given(cams=st.lists(w2c_matrices(), min_size=2, max_size=6), depths=st.lists(st.floats(0.1, 50), min_size=6,
       max_size=6), exponent=st.floats(-6, 6))
def test_angles_do_not_change_with_the_world_scale(cams, depths, exponent):
    w2c = np.stack([c.numpy() for c in cams])
    d = np.asarray(depths[:len(cams)])
    scaled = w2c.copy()
    scale = 10.0 ** exponent
    scaled[:, :3, 3] *= scale
    np.testing.assert_allclose(angle_matrix(scaled, d * scale), angle_matrix(w2c, d), atol=1e-7)
    assert np.isfinite(angle_matrix(scaled, d * scale)).all()


def test_the_spanning_tree_bridges_two_groups_nearest_neighbours_never_join():
    # two tight groups 90° apart: every photo's nearest neighbour is 2° away, the gap between the groups is 86°
    gaps = gaps_from_poses(ring([0, 2, 4, 90, 92, 94]), np.full(6, 3.0), threshold_deg=15.0)
    assert gaps.max_deg == pytest.approx(2.0) and gaps.widest_deg == pytest.approx(86.0)
    assert [(i, j) for i, j, _ in gaps.gaps] == [(2, 3)] and gaps.extra_photos == math.ceil(86 / 15) - 1
    assert "about 5 more photos" in gaps.describe() and gaps.exceeds


def test_photos_to_split_is_ceil_angle_over_threshold_minus_one():
    assert [photos_to_split(g, 15.0) for g in (0.0, 14.9, 15.0, 15.1, 30.0, 31.0, 45.0, 180.0)] == \
        [0, 0, 0, 1, 1, 2, 2, 11]


@given(angles=st.lists(st.floats(0, 360), min_size=2, max_size=14, unique=True),
       threshold=st.floats(3, 60), radius=st.floats(0.01, 100))
def test_the_extra_photos_close_every_gap(angles, threshold, radius):
    w2c = ring(angles, radius)
    gaps = gaps_from_poses(w2c, np.full(len(angles), radius), threshold_deg=threshold)
    assert gaps.extra_photos == sum(photos_to_split(g, threshold) for _, _, g in gaps.gaps)
    added = []
    for i, j, _ in gaps.gaps:  # the suggested photos, evenly along the shorter arc between each gap's two ends
        delta = (angles[j] - angles[i] + 180.0) % 360.0 - 180.0
        k = photos_to_split(abs(delta), threshold)
        added += [angles[i] + delta * s / (k + 1) for s in range(1, k + 1)]
    assert len(added) == gaps.extra_photos
    dense = gaps_from_poses(ring(list(angles) + added, radius), np.full(len(angles) + len(added), radius),
                            threshold_deg=threshold)
    assert not dense.exceeds and dense.extra_photos == 0
    assert dense.widest_deg <= threshold * (1 + 1e-6)


def test_spanning_gaps_is_a_minimum_spanning_tree():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(9, 2))
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    edges = spanning_gaps(dist)
    assert len(edges) == 8 and len({frozenset(e[:2]) for e in edges}) == 8
    assert sum(e[2] for e in edges) == pytest.approx(minimum_spanning_tree(dist).sum())
    assert spanning_gaps(np.zeros((1, 1))) == []


# ------------------------------------------------------------------------------------------ Scenes

def test_scene_depths_prefer_the_sfm_points_then_near_far(tmp_path):
    scene = ring_scene(tmp_path, 3, radius=4.0)
    depths, sources = scene_depths(scene)
    assert sources == ["near/far"] * 3 and depths == pytest.approx([4.0] * 3)  # sqrt(2 * 8)
    # view 0 sees points 1 unit in front of the centre (depth 3), view 1 none, view 2 behind-camera points only
    c0 = scene.centers()[0]
    toward = -c0 / np.linalg.norm(c0)
    pts0 = np.stack([c0 + 3.0 * toward + 0.01 * k * np.array([0, 1, 0]) for k in range(5)])
    behind = np.stack([scene.centers()[2] + 2 * scene.centers()[2]])
    write_points_npz(tmp_path / "sparse_points.npz", np.concatenate([pts0, behind]),
                     [np.arange(5), np.zeros(0, np.int64), np.array([5])])
    depths, sources = scene_depths(scene)
    assert sources == ["points", "near/far", "near/far"] and depths[0] == pytest.approx(3.0)
    assert scene_depths(scene, points=False)[1] == ["near/far"] * 3
    gaps = capture_gaps(scene)
    assert dict(gaps.depth_sources) == {"points": 1, "near/far": 2}
    assert gaps.to_dict()["line"] == gaps.describe()


def test_the_ingest_report_prints_the_line_for_a_wide_gap_capture_only(tmp_path):
    wide, dense = ring_scene(tmp_path / "wide", 8), ring_scene(tmp_path / "dense", 72)
    said = {}
    for name, scene in (("wide", wide), ("dense", dense)):
        report = IngestReport(source=name, format="photos")
        report.save(scene.root)
        said[name] = report.format_text()
        assert report.details["capture_gaps"]["exceeds"] == (name == "wide")
    line = capture_gaps(wide).describe()
    assert line in said["wide"] and "45° apart" in line and "about 14 more photos" in line  # 7 gaps of 45°
    assert "capture gaps" not in said["dense"]
    assert "capture_gaps" in (wide.root / "ingest_report.json").read_text()


def test_an_ingest_report_without_a_scene_beside_it_says_nothing(tmp_path):
    report = IngestReport(source="x", format="re10k")
    report.save(tmp_path)
    assert "capture_gaps" not in report.details and "capture gaps" not in report.format_text()


def test_the_flythrough_says_the_line_for_a_wide_gap_scene_only(tmp_path, capsys):
    wide, dense = ring_scene(tmp_path / "wide", 8), ring_scene(tmp_path / "dense", 72)
    assert capture_gap_line(wide.root) == f"capture: {capture_gaps(wide).describe()}"
    assert capture_gap_line(dense.root) is None and capture_gap_line(tmp_path / "nothing") is None
    for scene, expect in ((wide, True), (dense, False)):
        args = argparse.Namespace(input=str(scene.root), output=str(tmp_path / "fly.mp4"))
        on_frame = capture_note(args, FlythroughConfig())  # a Scene input: said now, before the model loads
        assert ("capture:" in capsys.readouterr().err) == expect
        on_frame(1, 10)
        assert capsys.readouterr().err == ""  # once only
    assert capture_note(args, FlythroughConfig(progress=False)) is None  # --quiet


def test_the_flythrough_of_photos_says_it_at_the_first_frame_from_the_ingested_scene(tmp_path, capsys):
    seen = []
    args = argparse.Namespace(input=str(tmp_path / "photos"), output=str(tmp_path / "fly.mp4"))
    on_frame = capture_note(args, FlythroughConfig(), then=lambda done, total: seen.append(done))
    assert capsys.readouterr().err == ""  # nothing ingested yet
    ring_scene(tmp_path / "fly_scene", 8)  # where run_flythrough ingests to: <video stem>_scene
    on_frame(1, 10)
    on_frame(2, 10)
    err = capsys.readouterr().err
    assert err.count("capture:") == 1 and "45° apart" in err and seen == [1, 2]


# ------------------------------------------------------------------------------------------ the script

def test_the_script_scores_only_the_middle_target_of_each_gap(tmp_path):
    scene = ring_scene(tmp_path, 24)  # 15° apart
    for gap in (2, 4, 8):
        index = angle_curve.middle_triplets(scene, gap, 5)
        assert len(index) == 5
        for entry in index.values():
            i, j = entry["context"]
            assert j - i == gap and entry["target"] == [i + gap // 2]
        angles = angle_curve.triplet_angles(scene, index)
        assert set(angles) == set(index)
        np.testing.assert_allclose(list(angles.values()), 15.0 * gap, rtol=1e-6)
    assert len(angle_curve.middle_triplets(scene, 2, 100)) == 22  # all of them, each once


def test_the_script_leaves_out_triplets_across_a_jump_in_capture_order(tmp_path):
    # two stretches of a ring, 10° steps, captured one after the other: views 0-5 at 0-50°, 6-11 at 200-250°
    degrees = [10.0 * k for k in range(6)] + [200.0 + 10.0 * k for k in range(6)]
    views = [View(f"v{i}", f"images/v{i}.png", 64, 48, K, w2c, 1.5, 6.0) for i, w2c in enumerate(ring(degrees))]
    scene = Scene(tmp_path, views, {})
    index = angle_curve.middle_triplets(scene, 2, 100)
    assert [e["context"][0] for e in index.values()] == [0, 1, 2, 3, 6, 7, 8, 9]
    np.testing.assert_allclose(list(angle_curve.triplet_angles(scene, index).values()), 20.0, rtol=1e-6)
    with pytest.raises(angle_curve.CurveError, match="without a jump"):
        angle_curve.middle_triplets(scene, 6, 5)


def test_the_script_refuses_odd_or_too_long_gaps(tmp_path):
    scene = ring_scene(tmp_path, 24)
    with pytest.raises(angle_curve.CurveError, match="even"):
        angle_curve.middle_triplets(scene, 3, 5)
    with pytest.raises(angle_curve.CurveError, match="too few"):
        angle_curve.middle_triplets(scene, 30, 5)


def test_the_script_sets_eval_config_fields_and_refuses_unknown_ones():
    from pipelines.evaluation.evaluate import EvalConfig

    cfg = angle_curve.apply_eval_options(EvalConfig(), ["grids=0", "size=[128, 96]", "normalize=False",
                                                        "options.K=12"])
    assert cfg.grids == 0 and cfg.size == (128, 96) and cfg.normalize is False and cfg.options.K == 12
    with pytest.raises(angle_curve.CurveError, match="no field 'bogus'"):
        angle_curve.apply_eval_options(EvalConfig(), ["bogus=1"])
    with pytest.raises(angle_curve.CurveError, match="KEY=VALUE"):
        angle_curve.apply_eval_options(EvalConfig(), ["grids"])


def test_the_script_summarizes_a_gap_with_or_without_edge_figures():
    triplets = [{"angle_deg": 10.0, "metrics": {"model": {"psnr": 20.0, "ssim": 0.5, "edge_p": 0.8},
                                                "nearest": {"psnr": 18.0, "ssim": 0.4}}},
                {"angle_deg": 20.0, "metrics": {"model": {"psnr": 22.0, "ssim": 0.7, "edge_p": None},
                                                "nearest": {"psnr": 16.0, "ssim": 0.2}}}]
    row = angle_curve.gap_summary(4, triplets)
    assert row["angle_mean"] == 15.0 and row["psnr_model"] == 21.0 and row["psnr_nearest"] == 17.0
    assert row["edge_p_model"] == 0.8 and row["edge_r_model"] is None and row["edge_p_nearest"] is None
    run = {"label": "x", "meta": {"size_wh": "256x256"}, "curves": {"s": [row]}}
    table = angle_curve.markdown([run])
    assert "| 4 | 2 | 15.0 (10.0-20.0) | 21.00 | 17.00 | 4.00 |" in table and "edge P model" in table
