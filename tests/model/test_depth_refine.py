"""Depth refinement against other photos and the cross-view agreement filter, on a textured plane whose
depth is known: a wrong depth is pulled to the photos', a right one stays, flat images and 'off' change
nothing; points move along their source rays; extremes (one view, duplicated views, every point
contradicted, world scale)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from pointweave.cameras import Cameras
from pointweave.errors import PointWeaveError
from pointweave.model.agreement import AgreementConfig, contradicted, drop_contradicted
from pointweave.model.points import PointSet, lift_points
from pointweave.model.refine import (
    REFINE_LEVELS,
    RefineConfig,
    apply_correction,
    nearest_supports,
    refine_config,
    refine_depths,
)

S = 4
H = W = 64
FX = 60.0
PLANE_Z = 2.0
C, R = 8, 2


def _texture(seed: int = 0) -> torch.Tensor:
    """A smooth random texture ``(1, 1, 96, 96)`` in [0, 1]."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, 24, 24, generator=gen)
    return F.interpolate(coarse, size=(96, 96), mode="bicubic", align_corners=False).clamp(0, 1)


def _cameras(xs: list[float], scale: float = 1.0) -> Cameras:
    """Cameras at (x·scale, 0, 0) looking along +z, batch (1, V)."""
    V = len(xs)
    K = torch.tensor([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]]).expand(1, V, 3, 3).clone()
    w2c = torch.eye(4).expand(1, V, 4, 4).clone()
    for v, x in enumerate(xs):
        w2c[0, v, 0, 3] = -x * scale
    return Cameras(K, w2c, H, W)


def _images(cams: Cameras, scale: float = 1.0, flat: bool = False) -> torch.Tensor:
    """What each camera sees of the textured plane z = PLANE_Z·scale: ``(1, V, 3, H, W)``."""
    tex = _texture()
    V = cams.K.shape[1]
    out = []
    for v in range(V):
        cx = -float(cams.w2c[0, v, 0, 3])
        u = torch.arange(W) + 0.5
        r = torch.arange(H) + 0.5
        X = cx + (u - W / 2) * PLANE_Z * scale / FX
        Y = (r - H / 2) * PLANE_Z * scale / FX
        # texture coordinates: the plane's [-1.5, 1.5]·scale square
        gx = (X / (1.5 * scale)).view(1, W).expand(H, W)
        gy = (Y / (1.5 * scale)).view(H, 1).expand(H, W)
        img = F.grid_sample(tex, torch.stack([gx, gy], -1)[None], align_corners=False, padding_mode="border")
        out.append(img[0].expand(3, H, W))
    images = torch.stack(out)[None]
    return torch.full_like(images, 0.5) if flat else images


def _points(cams: Cameras, depth_factor: list[float], scale: float = 1.0, flat: bool = False) -> PointSet:
    V = cams.K.shape[1]
    cell = torch.stack([torch.full((H // S, W // S), PLANE_Z * scale * f) for f in depth_factor])[None]
    positions, dirs, view = lift_points(cell, cams, S)
    M = positions.shape[1]
    full = cell.repeat_interleave(S, -2).repeat_interleave(S, -1)
    return PointSet(positions=positions, base=torch.zeros(1, M, C), mats=torch.zeros(1, M, C, R), dirs=dirs,
                    colors=torch.rand(1, M, 3), confidence=torch.ones(1, M), source_view=view,
                    images=_images(cams, scale, flat), cameras=cams, depths=full,
                    near=torch.full((1, V), 0.5 * scale), far=torch.full((1, V), 10.0 * scale))


def _interior(correction: torch.Tensor) -> torch.Tensor:
    """The cells away from the image border (a support sees them at every hypothesis)."""
    return correction[..., 3:-3, 3:-3]


CFG = RefineConfig(hypotheses=17, log_range=0.3, rounds=2, patch=7, supports=2, best_of=1, prior_weight=0.05)


def test_a_wrong_depth_is_pulled_to_the_depth_the_photos_agree_on():
    cams = _cameras([-0.3, 0.0, 0.3])
    points = _points(cams, [1.2, 1.2, 1.2])
    result = refine_depths(points, None, CFG)
    err_before = math.log(1.2)
    err_after = (_interior(result.correction).log() + err_before).abs()
    assert float(err_after.median()) < 0.15 * err_before
    assert result.changed > 0.5


def test_a_stronger_prior_stays_nearer_the_backbone_depth():
    cams = _cameras([-0.3, 0.0, 0.3])
    points = _points(cams, [1.2, 1.2, 1.2])
    moves = [float(_interior(refine_depths(points, None, dataclasses.replace(CFG, prior_weight=w)).correction)
                   .log().abs().median()) for w in (0.0, 0.05, 0.5, 5.0)]
    assert all(a >= b - 1e-4 for a, b in zip(moves, moves[1:], strict=False))
    assert moves[0] > 0.1 and moves[-1] < 0.05


def test_a_right_depth_stays():
    cams = _cameras([-0.3, 0.0, 0.3])
    points = _points(cams, [1.0, 1.0, 1.0])
    result = refine_depths(points, None, CFG)
    assert float(_interior(result.correction).log().abs().median()) < 0.01


def test_support_photos_count_like_context_views():
    """The same three photos, two as context and one as support, refine the context depths as well."""
    cams = _cameras([-0.3, 0.0, 0.3])
    full = _points(cams, [1.2, 1.2, 1.2])
    ctx_cams = Cameras(cams.K[:, :2], cams.w2c[:, :2], H, W)
    ctx = _points(ctx_cams, [1.2, 1.2])
    support = (full.images[:, 2:], Cameras(cams.K[:, 2:], cams.w2c[:, 2:], H, W))
    with_support = refine_depths(ctx, support, CFG)
    err = (_interior(with_support.correction).log() + math.log(1.2)).abs()
    assert float(err.median()) < 0.15 * math.log(1.2)


def test_flat_photos_give_no_evidence_and_change_nothing():
    cams = _cameras([-0.3, 0.0, 0.3])
    points = _points(cams, [1.2, 1.2, 1.2], flat=True)
    result = refine_depths(points, None, CFG)
    assert torch.equal(result.correction, torch.ones_like(result.correction))
    assert result.changed == 0.0


def test_off_is_the_identity():
    cams = _cameras([-0.15, 0.15])
    points = _points(cams, [1.2, 1.2])
    assert refine_depths(points, None, "off") is None
    assert refine_depths(points, None, None) is None
    assert refine_config("off") is None and set(REFINE_LEVELS) >= {"off", "fast", "full"}


def test_one_view_or_a_duplicated_view_has_no_support():
    one = _cameras([0.0])
    result = refine_depths(_points(one, [1.2]), None, CFG)
    assert torch.equal(result.correction, torch.ones_like(result.correction))
    dup = _cameras([0.0, 0.0])
    result = refine_depths(_points(dup, [1.2, 1.2]), None, CFG)
    assert torch.equal(result.correction, torch.ones_like(result.correction))


def test_nearest_supports_skip_the_same_photo_and_photos_facing_away():
    centers = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0.5, 0, 0], [0.2, 0, 0]])
    axes = torch.tensor([[0.0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, -1]])
    chosen = nearest_supports(centers[0], axes[0], centers, axes, 5).tolist()
    assert chosen == [2, 1]


@settings(max_examples=20, deadline=None)
@given(scale=st.floats(1e-3, 1e3))
def test_refinement_does_not_depend_on_the_world_scale(scale):
    cams = _cameras([-0.3, 0.0, 0.3], scale=scale)
    result = refine_depths(_points(cams, [1.2, 1.2, 1.2], scale=scale), None, CFG)
    reference = refine_depths(_points(_cameras([-0.3, 0.0, 0.3]), [1.2, 1.2, 1.2]), None, CFG)
    assert torch.allclose(result.correction, reference.correction, atol=2e-3)


@settings(max_examples=30, deadline=None)
@given(factor=st.floats(0.25, 4.0), seed=st.integers(0, 10**6))
def test_apply_correction_moves_points_along_their_source_rays(factor, seed):
    gen = torch.Generator().manual_seed(seed)
    cams = _cameras([-0.2, 0.3])
    points = _points(cams, [1.0, 0.9])
    correction = torch.exp(torch.empty(1, 2, H // S, W // S).uniform_(-1, 1, generator=gen)) * factor
    moved = apply_correction(points, correction, S)
    before, z_before = cams.project(points.positions.view(1, 1, -1, 3).expand(1, 2, -1, 3))
    after, z_after = cams.project(moved.positions.view(1, 1, -1, 3).expand(1, 2, -1, 3))
    for v in range(2):
        own = points.source_view[0] == v
        assert torch.allclose(before[0, v, own], after[0, v, own], atol=1e-3)  # the same source pixel
        expected = correction[0, v].flatten()
        assert torch.allclose(z_after[0, v, own] / z_before[0, v, own], expected, rtol=1e-4)
    assert torch.isfinite(moved.depths).all() and (moved.depths > 0).all()
    assert torch.equal(apply_correction(points, torch.ones_like(correction), S).positions, points.positions)


def test_config_values_are_checked():
    for bad in ({"hypotheses": 4}, {"hypotheses": 1}, {"patch": 2}, {"log_range": 0}, {"supports": 0},
                {"margin": -1}, {"log_range": float("nan")}):
        with pytest.raises(PointWeaveError):
            RefineConfig(**bad)
    with pytest.raises(PointWeaveError):
        refine_config("extreme")
    with pytest.raises(PointWeaveError):
        apply_correction(_points(_cameras([0.0, 0.1]), [1.0, 1.0]), torch.ones(1, 2, 3, 3), S)


# ------------------------------------------------------------------ agreement
def test_views_that_agree_contradict_nothing():
    cams = _cameras([-0.15, 0.15])
    assert int(contradicted(_points(cams, [1.0, 1.0])).sum()) == 0


def test_the_nearer_copy_of_a_surface_is_dropped_and_the_other_kept():
    cams = _cameras([-0.15, 0.15])
    points = _points(cams, [0.7, 1.0])
    counts = contradicted(points)
    near_view = points.source_view[0] == 0
    # view 0's points that view 1 sees are free space in view 1; view 1's points are behind view 0's surface
    assert int(counts[0, ~near_view].sum()) == 0
    assert float((counts[0, near_view] > 0).float().mean()) > 0.6
    kept, dropped = drop_contradicted(points)
    assert 0.3 < dropped < 0.5
    assert kept.num_points == points.num_points - int((counts > 0).sum())


def test_one_view_and_duplicated_views_keep_every_point():
    one = _points(_cameras([0.0]), [1.0])
    assert drop_contradicted(one)[0].num_points == one.num_points
    dup = _points(_cameras([0.0, 0.0]), [1.0, 1.0])
    assert drop_contradicted(dup)[1] == 0.0


def test_a_set_whose_every_point_is_contradicted_is_kept_whole():
    cams = _cameras([0.0, 0.0])
    points = _points(cams, [0.5, 0.5])
    points.depths = points.depths * 4  # every view sees far behind every point
    assert bool((contradicted(points) > 0).all())
    kept, dropped = drop_contradicted(points)
    assert kept.num_points == points.num_points and dropped == 0.0


@settings(max_examples=25, deadline=None)
@given(factor=st.floats(0.5, 1.5), tolerance=st.floats(0.02, 0.3))
def test_a_point_is_contradicted_exactly_when_it_is_nearer_than_the_tolerance(factor, tolerance):
    cams = _cameras([0.0, 0.0])  # the same camera twice: every point is seen, by the same pixel
    points = _points(cams, [factor, 1.0])
    if abs(abs(math.log(factor)) - tolerance) < 1e-3:
        return  # on the boundary float rounding decides
    counts = contradicted(points, AgreementConfig(tolerance=tolerance, window=1))
    # view 0's points lie in front of view 1's surface when view 0 is nearer, and the other way round
    assert bool((counts[0, points.source_view[0] == 0] > 0).all()) == (math.log(factor) < -tolerance)
    assert bool((counts[0, points.source_view[0] == 1] > 0).all()) == (math.log(factor) > tolerance)
    assert bool((counts[0, points.source_view[0] == 0] > 0).any()) == (math.log(factor) < -tolerance)


def test_agreement_config_values_are_checked():
    for bad in ({"tolerance": -0.1}, {"window": 2}, {"min_views": 0}):
        with pytest.raises(PointWeaveError):
            AgreementConfig(**bad)


def test_refined_and_filtered_sets_stay_finite_at_extreme_depth_errors():
    cams = _cameras([-0.3, 0.0, 0.3])
    for factor in (0.2, 5.0):
        points = _points(cams, [factor] * 3)
        result = refine_depths(points, None, CFG)
        moved = apply_correction(points, result.correction, S)
        kept, _ = drop_contradicted(moved)
        assert np.isfinite(kept.positions.numpy()).all()
        assert bool((result.correction > 0).all())


class _DictMemo:
    def __init__(self):
        self.depths = {}

    def get(self, view):
        return self.depths.get(view)

    def put(self, view, depth):
        self.depths[view] = depth.clone()


def test_a_memo_refines_each_photo_once_and_hands_its_depth_on(monkeypatch):
    import pointweave.model.refine as refine

    cams = _cameras([-0.3, 0.0, 0.3])
    points = _points(cams, [1.2, 1.2, 1.2])
    memo = _DictMemo()
    first = refine_depths(points, None, CFG, memo=memo)
    assert set(memo.depths) == {0, 1, 2}
    calls = []
    original = refine._sweep_view
    monkeypatch.setattr(refine, "_sweep_view", lambda *a, **k: calls.append(1) or original(*a, **k))
    other = _points(cams, [0.9, 0.9, 0.9])  # another encode of the same photos, another backbone depth
    second = refine_depths(other, None, CFG, memo=memo)
    assert not calls  # nothing swept again
    # the refined depth is the memo's, whatever the new encode's own depth was
    refined_first = PLANE_Z * 1.2 * first.correction
    refined_second = PLANE_Z * 0.9 * second.correction
    assert torch.allclose(refined_first, refined_second, rtol=1e-5)
    with pytest.raises(PointWeaveError):
        batch = _points(cams, [1.0, 1.0, 1.0])
        batch.depths = batch.depths.expand(2, -1, -1, -1)
        refine_depths(batch, None, CFG, memo=memo)


def test_the_fly_through_memo_keeps_world_units_across_normalizations():
    from pipelines.render.depth_memo import PhotoDepthMemo

    memo = PhotoDepthMemo()
    a = memo.for_set([4, 7], scale=2.0)
    a.put(1, torch.full((3, 3), 1.5))  # photo 7 at 1.5 normalized units = 3.0 world units
    b = memo.for_set([7, 9], scale=0.5)
    assert torch.allclose(b.get(0), torch.full((3, 3), 6.0))  # 3.0 world units in b's frame
    assert b.get(1) is None


# ------------------------------------------------------------------ the pipelines
@pytest.fixture(scope="module")
def procedural_scene(tmp_path_factory):
    from synth.scenes import ProceduralConfig, write_scene

    root = tmp_path_factory.mktemp("refine_scene")
    write_scene(3, root / "scene", ProceduralConfig(size=(48, 48), regime_weights={"orbit": 1.0}, supersample=1),
                num_views=6)
    return root / "scene"


def test_support_photos_never_include_a_target_or_a_context_view(procedural_scene):
    from pointweave.scene import Scene
    from pointweave.views import prepare_with_support, support_indices

    scene = Scene.load(procedural_scene)
    for count in (1, 2, 10):
        chosen = support_indices(scene, [1, 3], exclude=[2], count=count)
        assert not {1, 2, 3} & set(chosen) and len(chosen) == len(set(chosen))
        assert len(chosen) <= min(2 * count, len(scene.views) - 3)
    ctx, tgt, sup, _ = prepare_with_support(scene, [1, 3], [2], support_count=2, size=(32, 32))
    assert tgt.cameras.K.shape[1] == 1 and sup.images.shape[1] == len(support_indices(scene, [1, 3], [2], 2))
    assert prepare_with_support(scene, [1, 3], [2], support_count=0, size=(32, 32))[2] is None


def test_a_refined_fly_through_refines_each_photo_once(procedural_scene, tmp_path, monkeypatch):
    from pipelines.cli import main
    from pipelines.render.depth_memo import SetDepthMemo

    puts = []
    original = SetDepthMemo.put
    monkeypatch.setattr(SetDepthMemo, "put", lambda self, v, d: puts.append(self.order[v]) or original(self, v, d))
    common = [str(procedural_scene), "--frames", "8", "--size", "32x32", "--untrained", "--quiet",
              "--output-format", "images", "--context", "2"]
    assert main(["flythrough", *common, "-o", str(tmp_path / "off"), "--refine", "off"]) == 0
    assert not puts
    assert main(["flythrough", *common, "-o", str(tmp_path / "on"), "--refine", "fast", "--agreement", "0.1"]) == 0
    assert puts and len(puts) == len(set(puts))  # no photo refined twice
    off = sorted((tmp_path / "off").glob("*.png"))
    on = sorted((tmp_path / "on").glob("*.png"))
    assert len(off) == len(on) == 8


def test_eval_refine_records_its_setting(procedural_scene, tmp_path):
    from pipelines.cli import main

    out = tmp_path / "eval"
    assert main(["eval", str(procedural_scene), "-o", str(out), "--size", "32x32", "--untrained", "--max-entries", "2",
                 "--methods", "model", "--refine", "fast", "--agreement", "0.1", "--grids", "0"]) == 0
    meta = json.loads((out / "summary.json").read_text())["meta"]
    assert meta["refine"] == "fast" and meta["agreement"] == 0.1
    assert np.isfinite(json.loads((out / "summary.json").read_text())["methods"]["model"]["psnr"])


def test_bad_geometry_flags_fail_with_one_line(procedural_scene, tmp_path, capsys):
    from pipelines.cli import main

    for flags in (["--refine", "extreme"], ["--agreement", "lots"]):
        with pytest.raises(SystemExit) as err:
            main(["eval", str(procedural_scene), "-o", str(tmp_path / "x"), "--untrained", *flags])
        assert err.value.code != 0
    assert not (tmp_path / "x").exists()
