"""Edge precision / recall (issue #28): what moves them, their undefined cases, and their place in eval."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from kornia.filters import gaussian_blur2d

from pipelines.evaluation.metrics import canny_edges, edge_scores, edge_threshold

H, W, MARGIN = 96, 128, 12


def _canvas(seed: int) -> torch.Tensor:
    """Random coloured rectangles (8-23 px, overlapping) on grey, ``(3, H + 2 MARGIN, W + 2 MARGIN)``: hard
    edges, mostly farther apart than the tolerance. They keep MARGIN px inside every crop of :func:`_crop`
    (shifts up to 8 px), so no edge, and no hysteresis chain, is cut by a crop's border: a shifted crop
    shows the same edges, moved."""
    rng = np.random.default_rng(seed)
    img = np.full((3, H + 2 * MARGIN, W + 2 * MARGIN), 0.5)
    for _ in range(H * W // 300):
        hh, ww = rng.integers(8, 24, size=2)
        y0, x0 = rng.integers(2 * MARGIN, H - hh + 1), rng.integers(2 * MARGIN, W - ww + 1)
        img[:, y0:y0 + hh, x0:x0 + ww] = rng.random(3)[:, None, None]
    return torch.from_numpy(img)


def _crop(canvas: torch.Tensor, dy: int = 0, dx: int = 0) -> torch.Tensor:
    """The ``(3, H, W)`` view of ``canvas`` moved by (dy, dx) px: a shift without wrapped-in borders."""
    return canvas[:, MARGIN - dy:MARGIN - dy + H, MARGIN - dx:MARGIN - dx + W]


def _photo_and(seed: int, dy: int = 0, dx: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    canvas = _canvas(seed)
    return _crop(canvas), _crop(canvas, dy, dx)


SEEDS = [0, 1, 2]


@pytest.mark.parametrize("seed", SEEDS)
def test_identical_textured_images_score_one(seed):
    photo, _ = _photo_and(seed)
    precision, recall = edge_scores(photo, photo)
    assert precision.shape == recall.shape == ()
    assert float(precision) == 1.0 and float(recall) == 1.0
    assert canny_edges(photo, photo).any()


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("shift", [(1, 0), (0, 1), (1, 1), (0, 2), (-2, 0)])
def test_a_shift_within_the_tolerance_keeps_both_high(seed, shift):
    photo, render = _photo_and(seed, *shift)
    precision, recall = edge_scores(render, photo)
    assert float(precision) >= 0.95 and float(recall) >= 0.95


@pytest.mark.parametrize("seed", SEEDS)
def test_a_shift_beyond_the_tolerance_lowers_both_unless_the_tolerance_covers_it(seed):
    photo, render = _photo_and(seed, 6, 6)  # every edge moves 6 px across itself
    precision, recall = edge_scores(render, photo)
    assert float(precision) < 0.6 and float(recall) < 0.6
    # the same pair with a tolerance beyond the 8.5 px diagonal: matched again (but for the edges the
    # shift moved in or out of the frame)
    wide_p, wide_r = edge_scores(render, photo, tolerance=9)
    assert float(wide_p) >= 0.9 and float(wide_r) >= 0.9
    # and a tolerance of 0 asks for the exact pixel: the 1 px shift no longer passes everywhere
    photo1, render1 = _photo_and(seed, 1, 1)
    exact_p, exact_r = edge_scores(render1, photo1, tolerance=0)
    assert float(exact_p) < float(edge_scores(render1, photo1)[0])
    assert float(exact_r) < float(edge_scores(render1, photo1)[1])


@pytest.mark.parametrize("seed", SEEDS)
def test_blur_lowers_recall_and_keeps_precision(seed):
    photo, _ = _photo_and(seed)
    scores = [edge_scores(gaussian_blur2d(photo[None], (25, 25), (s, s))[0], photo) for s in (1.0, 2.0, 3.0)]
    recalls = [float(r) for _, r in scores]
    assert 1.0 > recalls[0] > recalls[1] > recalls[2]
    assert recalls[2] < 0.5  # sigma 3: most photo edges are gone from the render
    # what is left sits where the photo has its edges (NaN: nothing is left)
    assert all(math.isnan(float(p)) or float(p) > 0.9 for p, _ in scores)
    assert float(scores[0][0]) > 0.9


@pytest.mark.parametrize("seed", SEEDS)
def test_a_doubled_render_lowers_precision(seed):
    canvas = _canvas(seed)
    photo = _crop(canvas)
    doubled = (photo + _crop(canvas, 8, 8)) / 2  # a ghost of every edge 8 px off
    precision, recall = edge_scores(doubled, photo)
    assert float(precision) < 0.85
    assert float(precision) < float(edge_scores(photo, photo)[0])
    assert 0.0 <= float(recall) <= 1.0


def test_the_undefined_cases_are_nan_and_the_one_sided_ones_zero():
    photo, _ = _photo_and(0)
    flat = torch.full_like(photo, 0.4)
    black = torch.zeros_like(photo)
    # no photo edges: recall undefined; no render edges: precision undefined
    p, r = edge_scores(flat, flat)
    assert math.isnan(float(p)) and math.isnan(float(r))
    p, r = edge_scores(black, photo)
    assert math.isnan(float(p)) and float(r) == 0.0
    p, r = edge_scores(photo, flat)
    assert float(p) == 0.0 and math.isnan(float(r))
    p, r = edge_scores(black, torch.ones_like(photo))
    assert math.isnan(float(p)) and math.isnan(float(r))
    # faint noise on a flat photo stays below the threshold's floor: no edges made of noise
    g = torch.Generator().manual_seed(0)
    faint = (flat + 0.002 * torch.randn(flat.shape, generator=g, dtype=flat.dtype)).clamp(0, 1)
    assert not canny_edges(faint, faint).any()


def test_shapes_are_checked():
    photo, _ = _photo_and(0)
    with pytest.raises(ValueError, match="equal shapes"):
        edge_scores(photo, photo[:, :-1])
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, H, W\)"):
        edge_scores(photo[:2], photo[:2])
    with pytest.raises(ValueError, match="tolerance"):
        edge_scores(photo, photo, tolerance=-1)


@st.composite
def image_pairs(draw):
    """Two ``(3, h, w)`` images, h, w in [8, 40]: uniform noise, exact 0/1 pixels, constants, or smooth."""
    h, w = draw(st.integers(8, 40)), draw(st.integers(8, 40))
    seed = draw(st.integers(0, 2**32 - 1))
    g = torch.Generator().manual_seed(seed)

    def one(kind: str) -> torch.Tensor:
        if kind == "noise":
            return torch.rand(3, h, w, generator=g, dtype=torch.float64)
        if kind == "binary":  # values exactly 0 and 1
            return (torch.rand(3, h, w, generator=g) > 0.5).double()
        if kind == "smooth":
            return torch.nn.functional.avg_pool2d(torch.rand(1, 3, h, w, generator=g, dtype=torch.float64),
                                                  5, 1, 2, count_include_pad=False)[0]
        return torch.full((3, h, w), float(kind), dtype=torch.float64)

    kinds = st.sampled_from(["noise", "binary", "smooth", "0", "1", "0.5"])
    return one(draw(kinds)), one(draw(kinds))


@given(image_pairs())
def test_scores_are_shares_or_nan_exactly_when_a_side_has_no_edges(pair):
    pred, gt = pair
    precision, recall = edge_scores(pred, gt)
    for value in (float(precision), float(recall)):
        assert math.isnan(value) or 0.0 <= value <= 1.0
    assert math.isnan(float(precision)) == (not canny_edges(pred, gt).any())
    assert math.isnan(float(recall)) == (not canny_edges(gt, gt).any())
    # a photo scored against itself: perfect wherever it has edges
    self_p, self_r = edge_scores(gt, gt)
    expected = math.nan if not canny_edges(gt, gt).any() else 1.0
    assert float(self_p) == pytest.approx(expected, nan_ok=True)
    assert float(self_r) == pytest.approx(expected, nan_ok=True)


@given(image_pairs())
def test_swapping_render_and_photo_swaps_precision_and_recall_at_equal_thresholds(pair):
    # The thresholds come from the photo, so swapping the two images changes them and the edge maps
    # in general; with equal thresholds (a mirrored image has its photo's gradient distribution) the
    # edge maps stay and precision(a, b) is exactly recall(b, a).
    a, _ = pair
    for b in (a.flip(-1), a.flip(-2)):
        assert torch.equal(edge_threshold(a), edge_threshold(b))
        p_ab, r_ab = edge_scores(a, b)
        p_ba, r_ba = edge_scores(b, a)
        assert torch.equal(p_ab.nan_to_num(-1.0), r_ba.nan_to_num(-1.0))
        assert torch.equal(r_ab.nan_to_num(-1.0), p_ba.nan_to_num(-1.0))


@given(image_pairs(), image_pairs())
def test_batch_shape_does_not_change_the_scores(first, second):
    (a_pred, a_gt), (b_pred, b_gt) = first, second
    h, w = min(a_pred.shape[-2], b_pred.shape[-2]), min(a_pred.shape[-1], b_pred.shape[-1])
    preds = [x[..., :h, :w] for x in (a_pred, b_pred, a_gt)]
    gts = [x[..., :h, :w] for x in (a_gt, b_gt, b_pred)]
    singles = [edge_scores(p, g) for p, g in zip(preds, gts, strict=True)]
    flat_p, flat_r = edge_scores(torch.stack(preds), torch.stack(gts))
    nested_p, nested_r = edge_scores(torch.stack(preds * 2).view(2, 3, 3, h, w),
                                     torch.stack(gts * 2).view(2, 3, 3, h, w))
    assert flat_p.shape == (3,) and nested_p.shape == nested_r.shape == (2, 3)
    expected_p = torch.stack([p for p, _ in singles])
    expected_r = torch.stack([r for _, r in singles])
    for got_p, got_r in ((flat_p, flat_r), (nested_p[0], nested_r[0]), (nested_p[1], nested_r[1])):
        assert torch.equal(got_p.nan_to_num(-1.0), expected_p.nan_to_num(-1.0))
        assert torch.equal(got_r.nan_to_num(-1.0), expected_r.nan_to_num(-1.0))
    assert edge_threshold(torch.stack(gts)).shape == (3,)
    assert canny_edges(torch.stack(preds), torch.stack(gts)).shape == (3, h, w)


def test_float32_and_float64_inputs_agree():
    photo, render = _photo_and(1, 1, 0)
    p64, r64 = edge_scores(render, photo)
    p32, r32 = edge_scores(render.float(), photo.float())
    assert p32.dtype == torch.float64
    assert float(p32) == pytest.approx(float(p64), abs=0.02) and float(r32) == pytest.approx(float(r64), abs=0.02)


# ----------------------------------------------------------------------------------------------
# In the evaluation: the rows, the CSV and the table (the procedural scene of tests/evaluation/test_evaluate.py)


@pytest.fixture(scope="module")
def procedural_scene(tmp_path_factory):
    from pointweave.scene import Scene
    from synth.scenes import ProceduralConfig, write_scene

    folder = tmp_path_factory.mktemp("edge_eval") / "scene"
    write_scene(3, folder, ProceduralConfig(size=(32, 32)), num_views=4)
    return Scene.load(folder)


def test_evaluate_scene_rows_carry_the_edge_scores_of_the_render(procedural_scene, tmp_path):
    from pipelines.evaluation.baselines import nearest_view
    from pipelines.evaluation.evaluate import (
        METRICS,
        EvalConfig,
        evaluate_scene,
        format_table,
        photo_set_index,
        summarize,
        write_outputs,
    )
    from pointweave.views import prepare_views

    assert {"edge_p", "edge_r"} <= set(METRICS)
    index = photo_set_index(procedural_scene, gap=2)
    # the nearest view needs no model: any module satisfies the signature
    rows = evaluate_scene(torch.nn.Identity(), procedural_scene, index,
                          EvalConfig(size=(32, 32), methods=("nearest",), grids=0), "proc")
    assert len(rows) == sum(len(e["target"]) for e in index.values())
    for row in rows:
        for key in ("edge_p", "edge_r"):
            assert math.isnan(row[key]) or 0.0 <= row[key] <= 1.0
    # the row's numbers are edge_scores of the same images
    ctx, tgt, _ = prepare_views(procedural_scene, [0, 2], [1], size=(32, 32))
    render = nearest_view(ctx.cameras, ctx.images, tgt.cameras)[0][0].clamp(0, 1).float()
    expected_p, expected_r = edge_scores(render, tgt.images[0])
    first = next(r for r in rows if r["entry"] == "0000")
    assert first["edge_p"] == pytest.approx(float(expected_p[0]), nan_ok=True)
    assert first["edge_r"] == pytest.approx(float(expected_r[0]), nan_ok=True)

    summary = summarize(rows)
    write_outputs(tmp_path, rows, summary, meta={})
    header = (tmp_path / "per_target.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["edge_p", "edge_r"]
    assert (tmp_path / "per_scene.csv").read_text().splitlines()[0].split(",")[-3:] == ["edge_p", "edge_r", "entries"]
    table = format_table(summary).splitlines()
    assert table[0].split()[-2:] == ["edgeP", "edgeR"]
    mean = summary["nearest"]
    for value in (mean["edge_p"], mean["edge_r"]):
        assert value is None or any(f"{value:.3f}" in line for line in table[1:])


def test_format_table_reads_a_summary_without_edge_scores():
    from pipelines.evaluation.evaluate import format_table

    old = {"model": {"psnr": 20.0, "ssim": 0.5, "lpips": None, "sharpness": 0.9,
                     "scenes": {"s": {"psnr": 20.0, "ssim": 0.5, "lpips": None, "sharpness": 0.9, "entries": 1}}}}
    lines = format_table(old).splitlines()
    assert all(line.split()[-2:] == ["n/a", "n/a"] for line in lines[1:])
