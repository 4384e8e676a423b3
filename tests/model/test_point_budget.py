"""The adaptive point budget: the merge test counted analytically, the confidence threshold, the stride-8
budget, identity when off, renders of pruned sets, and properties on random scenes."""

from __future__ import annotations

import math
from dataclasses import asdict, fields

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pointweave.cameras import Cameras, project
from pointweave.config import config_from_dict
from pointweave.model import PointSet, PointWeave
from pointweave.model.budget import apply_budget, budget_setting, keep_mask, take_points
from pointweave.model.points import lift_points
from pointweave.options import PointBudget, RenderOptions
from pointweave.presets import POINT_BUDGETS, get_preset

S = 4  # lifting stride
H = W = 32  # 8 x 8 cells per view
C, R = 32, 8


def _cameras(centers_x: list[float], fx: float = 32.0) -> Cameras:
    """Cameras at (x, 0, 0) looking along +z (OpenCV axes), image H x W, batch (1, V)."""
    V = len(centers_x)
    K = torch.tensor([[fx, 0, W / 2], [0, fx, H / 2], [0, 0, 1]], dtype=torch.float32).expand(1, V, 3, 3).clone()
    w2c = torch.eye(4).expand(1, V, 4, 4).clone()
    for v, x in enumerate(centers_x):
        w2c[0, v, 0, 3] = -x  # t = −R c
    return Cameras(K, w2c, H, W)


def _point_set(cams: Cameras, cell_depths: torch.Tensor, confidence: torch.Tensor | None = None,
               seed: int = 0) -> PointSet:
    """A PointSet lifted from per-cell z-depths ``(1, V, h, w)``, with random features and images."""
    gen = torch.Generator().manual_seed(seed)
    B, V, h, w = cell_depths.shape
    positions, dirs, view = lift_points(cell_depths, cams, S)
    M = positions.shape[1]
    full_depth = cell_depths.repeat_interleave(S, -2).repeat_interleave(S, -1)
    return PointSet(
        positions=positions, base=torch.randn(B, M, C, generator=gen),
        mats=0.1 * torch.randn(B, M, C, R, generator=gen), dirs=dirs, colors=torch.rand(B, M, 3, generator=gen),
        confidence=torch.ones(B, M) if confidence is None else confidence, source_view=view,
        images=torch.rand(B, V, 3, H, W, generator=gen), cameras=cams, depths=full_depth,
        near=torch.full((B, V), 0.5), far=torch.full((B, V), 10.0))


def _target() -> Cameras:
    K = torch.tensor([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]).view(1, 1, 3, 3)
    w2c = torch.eye(4).view(1, 1, 4, 4).clone()
    w2c[0, 0, 0, 3] = -0.25
    return Cameras(K, w2c, H, W)


@pytest.fixture(scope="module")
def model() -> PointWeave:
    torch.manual_seed(0)
    return PointWeave(get_preset("cpu")).eval()  # renders given point sets: its encode budget plays no part


# ----------------------------------------------------------------------------- the merge test, by hand
def test_merge_drops_exactly_the_cells_an_earlier_view_sees_at_the_same_depth():
    # view 1 sits 0.5 to the right of view 0; a fronto-parallel plane at z = 2 shifts by
    # fx · 0.5 / 2 = 8 px = 2 cells: view 1's columns 0..5 land on view 0's columns 2..7 (same depth)
    # and are duplicates; its columns 6, 7 fall outside view 0 and are kept. View 0 keeps everything.
    cams = _cameras([0.0, 0.5])
    pts = _point_set(cams, torch.full((1, 2, 8, 8), 2.0))
    out = apply_budget(pts, PointBudget(mode="merge"))
    keep = keep_mask(pts, PointBudget(mode="merge"))[0].view(2, 8, 8)
    assert out.num_points == 64 + 8 * 2
    assert bool(keep[0].all())
    assert not bool(keep[1, :, :6].any()) and bool(keep[1, :, 6:].all())
    # the kept points are the originals, in their original order
    assert torch.equal(out.positions[0], pts.positions[0][keep.flatten()])
    assert torch.equal(out.source_view, pts.source_view[:, keep.flatten()])


def test_merge_keeps_points_at_another_depth_and_respects_the_tolerance():
    cams = _cameras([0.0, 0.5])
    depths = torch.full((1, 2, 8, 8), 2.0)
    depths[0, 1, :4] = 3.0  # view 1's upper half sees a surface behind view 0's plane: not a duplicate
    pts = _point_set(cams, depths)
    keep = keep_mask(pts, PointBudget(mode="merge", merge_tolerance=0.05))[0].view(2, 8, 8)
    assert bool(keep[1, :4].all())
    assert not bool(keep[1, 4:, :6].any())
    # a tolerance above |log 3/2| = 0.405 merges them too (into cells they land in)
    loose = keep_mask(pts, PointBudget(mode="merge", merge_tolerance=0.5))[0].view(2, 8, 8)
    assert int(loose[1].sum()) < int(keep[1].sum())


def test_merge_is_transitive_over_three_views():
    # view 2 (1.0 to the right) shifts by 4 cells into view 0 and 2 cells into view 1
    cams = _cameras([0.0, 0.5, 1.0])
    pts = _point_set(cams, torch.full((1, 3, 8, 8), 2.0))
    keep = keep_mask(pts, PointBudget(mode="merge"))[0].view(3, 8, 8)
    assert bool(keep[0].all())
    assert not bool(keep[1, :, :6].any()) and bool(keep[1, :, 6:].all())
    # view 2's columns 0..3 land in view 0; columns 4, 5 land on view 1's kept columns 6, 7; 6, 7 are new
    assert not bool(keep[2, :, :6].any()) and bool(keep[2, :, 6:].all())


def test_a_cell_emptied_by_the_confidence_test_covers_nothing():
    cams = _cameras([0.0, 0.5])
    conf = torch.ones(1, 2, 8, 8)
    conf[0, 0] = 0.05  # view 0 is unsure everywhere: its points go, view 1's copies must stay
    pts = _point_set(cams, torch.full((1, 2, 8, 8), 2.0), confidence=conf.reshape(1, -1))
    keep = keep_mask(pts, PointBudget(mode="merge+confidence", min_confidence=0.1))[0].view(2, 8, 8)
    assert not bool(keep[0].any()) and bool(keep[1].all())


# ----------------------------------------------------------------------------- confidence, stride 8, off
def test_confidence_threshold_drops_exactly_the_points_below_it():
    cams = _cameras([0.0, 0.5])
    conf = torch.linspace(0.0, 1.0, 128).view(1, 128)
    pts = _point_set(cams, torch.full((1, 2, 8, 8), 2.0), confidence=conf)
    out = apply_budget(pts, PointBudget(mode="confidence", min_confidence=0.25))
    assert torch.equal(out.confidence[0], conf[0][conf[0] >= 0.25])
    assert out.num_points == int((conf >= 0.25).sum())


def test_stride8_keeps_every_other_point_per_axis():
    cams = _cameras([0.0, 0.5])
    pts = _point_set(cams, torch.rand(1, 2, 8, 8) + 1.5)
    out = apply_budget(pts, budget_setting("stride8"))
    assert out.num_points == pts.num_points // 4
    keep = keep_mask(pts, budget_setting("stride8"))[0].view(2, 8, 8)
    assert bool(keep[:, ::2, ::2].all()) and int(keep.sum()) == 32


def test_adaptive_stride_keeps_full_density_exactly_in_blocks_with_depth_detail():
    cams = _cameras([0.0, 0.5])
    depths = torch.full((1, 2, 8, 8), 2.0)
    depths[0, 0, 3, 5] = 2.0 * math.exp(0.05)  # a bump in one cell of block (1, 2) of view 0
    depths[0, 1, 5, 1] = 2.0 * math.exp(-0.05)  # one cell of block (2, 0) of view 1
    pts = _point_set(cams, depths)
    budget = PointBudget(grid_step=2, detail_depth=0.03)
    keep = keep_mask(pts, budget)[0].view(2, 4, 2, 4, 2)  # (view, block row, row in block, block col, col)
    detailed = torch.zeros(2, 4, 4, dtype=torch.bool)
    detailed[0, 1, 2] = detailed[1, 2, 0] = True
    assert bool(keep[:, :, 0, :, 0].all())  # every block keeps its anchor
    others = keep.permute(0, 1, 3, 2, 4).reshape(2, 4, 4, 4)[..., 1:]  # the three non-anchor cells per block
    assert torch.equal(others.all(-1), detailed) and torch.equal(others.any(-1), detailed)
    assert apply_budget(pts, budget).num_points == 32 + 2 * 3
    # a threshold above the bump is plain stride 8; the bump is 0.05 in log depth
    above = keep_mask(pts, PointBudget(grid_step=2, detail_depth=0.06))
    assert torch.equal(above, keep_mask(pts, budget_setting("stride8")))


def test_adaptive_stride_tests_colour_detail():
    cams = _cameras([0.0, 0.5])
    pts = _point_set(cams, torch.full((1, 2, 8, 8), 2.0))
    pts.colors.fill_(0.5)
    cells = pts.colors[0].view(2, 8, 8, 3)
    cells[1, 6, 7, 2] = 0.7  # block (3, 3) of view 1, blue channel only
    keep = keep_mask(pts, PointBudget(grid_step=2, detail_color=0.1))[0].view(2, 8, 8)
    assert bool(keep[1, 6:8, 6:8].all()) and int(keep.sum()) == 32 + 3
    assert int(keep_mask(pts, PointBudget(grid_step=2, detail_color=0.25)).sum()) == 32
    assert int(keep_mask(pts, budget_setting("adaptive")).sum()) == 32 + 3  # the named budget tests colour too


def test_budgets_parse_from_names_and_field_lists():
    from pointweave.errors import PointWeaveError
    from pointweave.model.budget import parse_budget

    assert parse_budget("adaptive") == budget_setting("adaptive")
    assert parse_budget("off:grid_step=2,detail_color=0.06") == PointBudget(grid_step=2, detail_color=0.06)
    assert parse_budget("merge+confidence:merge_tolerance=0.02,min_confidence=0.3,detail_depth=none") == \
        PointBudget(mode="merge+confidence", merge_tolerance=0.02, min_confidence=0.3)
    for bad, words in (("stride16", "unknown point budget"), ("off:grid=2", "unknown field 'grid'"),
                       ("off:grid_step=two", "not a number"), ("off:detail_color=-1", "detail_color")):
        with pytest.raises(PointWeaveError, match=words):
            parse_budget(bad)


def test_off_is_the_identity_and_thresholds_never_empty_a_set():
    cams = _cameras([0.0, 0.5])
    pts = _point_set(cams, torch.full((1, 2, 8, 8), 2.0), confidence=torch.rand(1, 128) * 0.5)
    assert apply_budget(pts, PointBudget(mode="off")) is pts
    assert apply_budget(pts, None) is pts
    assert apply_budget(pts, budget_setting("merge"), training=True) is pts  # not in training by default
    out = apply_budget(pts, PointBudget(mode="confidence", min_confidence=0.9))
    assert out.num_points == 1 and float(out.confidence) == float(pts.confidence.max())


def test_budget_values_are_checked():
    from pointweave.errors import PointWeaveError

    with pytest.raises(PointWeaveError, match="mode"):
        PointBudget(mode="prune")
    with pytest.raises(PointWeaveError, match="grid_step"):
        PointBudget(grid_step=0)
    with pytest.raises(PointWeaveError, match="detail_depth"):
        PointBudget(grid_step=2, detail_depth=-1.0)
    with pytest.raises(PointWeaveError, match="detail_color"):
        PointBudget(grid_step=2, detail_color=float("nan"))
    assert not PointBudget(detail_depth=0.1).adaptive  # needs grid_step > 1
    with pytest.raises(PointWeaveError, match="unknown point budget"):
        budget_setting("stride16")


# ----------------------------------------------------------------------------- batches
def _stack(a: PointSet, b: PointSet) -> PointSet:
    """Two batch-1 point sets of the same size as one batch of 2."""
    kw = {}
    for f in fields(PointSet):
        x, y = getattr(a, f.name), getattr(b, f.name)
        kw[f.name] = (Cameras(torch.cat([x.K, y.K]), torch.cat([x.w2c, y.w2c]), H, W) if isinstance(x, Cameras)
                      else None if x is None else torch.cat([x, y]))
    return PointSet(**kw)


def test_batch_elements_are_pruned_alone_and_topped_up_with_their_own_points():
    cams = _cameras([0.0, 0.5])
    a = _point_set(cams, torch.full((1, 2, 8, 8), 2.0), seed=1)  # merge keeps 80 (see above)
    depths = torch.full((1, 2, 8, 8), 2.0)
    depths[0, 1] = 3.0  # b's view 1 sees a surface behind view 0's: merge keeps all 128
    b = _point_set(cams, depths, seed=2)
    budget = PointBudget(mode="merge")
    solo = [apply_budget(p, budget) for p in (a, b)]
    assert [s.num_points for s in solo] == [80, 128]
    out = apply_budget(_stack(a, b), budget)
    assert out.num_points == 128
    for i, s in enumerate(solo):  # each element holds at least its own kept points, and only its own points
        kept = {tuple(p.tolist()) for p in out.positions[i]}
        assert {tuple(p.tolist()) for p in s.positions[0]} <= kept
        assert kept <= {tuple(p.tolist()) for p in (a, b)[i].positions[0]}


# ----------------------------------------------------------------------------- rendering pruned sets
def test_renders_of_pruned_sets_are_finite(model):
    cams = _cameras([0.0, 0.5])
    depths = 2.0 + 0.3 * torch.rand(1, 2, 8, 8, generator=torch.Generator().manual_seed(3))
    pts = _point_set(cams, depths, confidence=torch.rand(1, 128, generator=torch.Generator().manual_seed(4)))
    with torch.inference_mode():
        for name in ("stride4", "stride8", "merge", "merge+conf"):
            out = model.render(apply_budget(pts, budget_setting(name)), _target(), K=8)
            assert torch.isfinite(out.image).all(), name
        one = apply_budget(pts, PointBudget(mode="confidence", min_confidence=1.0))
        assert one.num_points == 1 and torch.isfinite(model.render(one, _target(), K=8).image).all()


def test_dropping_exact_duplicates_changes_the_render_little(model):
    # Two identical cameras: view 1's points are exact copies of view 0's (same positions and
    # features), so with duplicates K candidates hold only K/2 distinct points. The merge drops all
    # of view 1; rendered with K/2 it sees the same distinct points as the full set with K, and comes
    # much closer to that render than dropping as many points at random (some cells lose both
    # copies) or than the full set with K/2 (half the distinct points). The cues that see the
    # duplication (entropy, the top-2 gap) keep it from being exact.
    cams = _cameras([0.0, 0.0])
    depths = 2.0 + 0.2 * torch.rand(1, 1, 8, 8, generator=torch.Generator().manual_seed(5))
    pts = _point_set(cams, depths.expand(1, 2, 8, 8).clone())
    for name in ("base", "mats", "colors"):
        t = getattr(pts, name).clone()
        t[:, 64:] = t[:, :64]
        setattr(pts, name, t)
    pts.images[:, 1] = pts.images[:, 0]
    merged = apply_budget(pts, PointBudget(mode="merge"))
    assert merged.num_points == 64 and bool((merged.source_view == 0).all())
    index = torch.sort(torch.randperm(128, generator=torch.Generator().manual_seed(6))[:64]).values
    rand = take_points(pts, index[None])
    with torch.inference_mode():
        ref = model.render(pts, _target(), K=16).image

        def diff(p: PointSet, k: int) -> float:
            return float((model.render(p, _target(), K=k).image - ref).abs().mean())

        d_merged, d_random, d_fewer = diff(merged, 8), diff(rand, 8), diff(pts, 8)
    assert d_merged < 0.75 * d_random and d_merged < 0.5 * d_fewer


# ----------------------------------------------------------------------------- encode integration, configs
def test_encode_applies_the_budget_in_eval_mode_only():
    from pointweave.model.synthetic import toy_views

    torch.manual_seed(0)
    net = PointWeave(get_preset("cpu"))
    stride8 = RenderOptions(point_budget=budget_setting("stride8"))
    ctx, _ = toy_views(height=32, width=32, targets=1, seed=0)
    with torch.no_grad():
        net.train()
        assert net.encode(ctx, stride8).num_points == 2 * 8 * 8
        net.eval()
        assert net.encode(ctx, stride8).num_points == 2 * 8 * 8 // 4
        full = RenderOptions(point_budget=budget_setting("stride4"))
        assert net.encode(ctx, full).num_points == 2 * 8 * 8
        # no options: the preset's budget (cpu: the adaptive stride, between the two)
        assert 2 * 8 * 8 // 4 <= net.encode(ctx).num_points <= 2 * 8 * 8
        preset = RenderOptions(point_budget=POINT_BUDGETS["cpu"])
        assert torch.equal(net.encode(ctx).positions, net.encode(ctx, preset).positions)


def test_old_configs_keep_their_budget_as_a_render_option_and_configs_without_one_get_the_presets():
    for name in ("cpu", "paper"):
        old = {**asdict(get_preset(name)), "knn_k_min": None, "render_chunk": 2048, "render_chunk_gpu": 65536}
        cfg, options = config_from_dict(old)
        assert cfg == get_preset(name) and options == RenderOptions()  # None: the preset's budget
        with_budget = {**old, "point_budget": asdict(budget_setting("stride8"))}
        assert config_from_dict(with_budget)[1].point_budget == budget_setting("stride8")
    assert POINT_BUDGETS["paper"].is_identity  # the paper lifts every point


def test_shipped_weights_load_with_the_cpu_default():
    from pointweave.pretrained import load_model, shipped_weights_path

    if not shipped_weights_path("cpu").is_file():
        pytest.skip("no shipped cpu weights")
    model, info = load_model("cpu")
    assert info.trained and model.budget_for(info.options) == POINT_BUDGETS["cpu"]
    _, stride8 = load_model("cpu", point_budget="stride8")
    assert stride8.options.point_budget == budget_setting("stride8") and model.cfg == stride8.config


def test_a_pruned_set_saves_and_loads(tmp_path):
    pts = _point_set(_cameras([0.0, 0.5]), torch.full((1, 2, 8, 8), 2.0))
    out = apply_budget(pts, PointBudget(mode="merge"))
    out.save(tmp_path / "p.pt")
    back = PointSet.load(tmp_path / "p.pt")
    assert back.num_points == 80 and torch.equal(back.positions, out.positions)


# ----------------------------------------------------------------------------- properties
@st.composite
def random_scenes(draw):
    V = draw(st.integers(2, 4))
    seed = draw(st.integers(0, 2**16))
    gen = torch.Generator().manual_seed(seed)
    xs = [0.0] + [draw(st.floats(-0.6, 0.6)) for _ in range(V - 1)]
    cams = _cameras(xs)
    # a shared smooth surface plus per-view noise (depth estimates that disagree a little)
    base = 2.0 + 0.5 * torch.rand(1, 1, 8, 8, generator=gen)
    depths = base * torch.exp(draw(st.floats(0.0, 0.1)) * torch.randn(1, V, 8, 8, generator=gen))
    conf = torch.rand(1, V * 64, generator=gen)
    budget = PointBudget(mode=draw(st.sampled_from(["off", "merge", "confidence", "merge+confidence"])),
                         merge_tolerance=draw(st.floats(0.0, 0.3)), min_confidence=draw(st.floats(0.0, 1.0)),
                         grid_step=draw(st.sampled_from([1, 1, 2])),
                         detail_depth=draw(st.sampled_from([None, 0.0, 0.02, 0.1])),
                         detail_color=draw(st.sampled_from([None, 0.3, 0.9])))
    return _point_set(cams, depths, confidence=conf, seed=seed), budget


def _covered(pts: PointSet, keep: torch.Tensor, m: int, tol: float) -> bool:
    """Is dropped point m the duplicate of a kept point of an earlier view (same cell, same depth)?"""
    v = int(pts.source_view[0, m])
    for u in range(v):
        K, w2c = pts.cameras.K[0, u].double(), pts.cameras.w2c[0, u].double()
        uv, z = project(pts.positions[0, m:m + 1].double(), K, w2c)
        if z.item() <= 0:
            continue
        cell = torch.floor(uv[0] / S).long()
        for j in torch.nonzero(keep & (pts.source_view[0] == u)).flatten().tolist():
            uvj, zj = project(pts.positions[0, j:j + 1].double(), K, w2c)
            if torch.equal(torch.floor(uvj[0] / S).long(), cell) and abs(math.log(z.item() / zj.item())) < tol:
                return True
    return False


@given(random_scenes())
def test_properties_of_the_budget(scene):
    pts, budget = scene
    keep = keep_mask(pts, budget)[0]
    out = apply_budget(pts, budget)
    M = pts.num_points
    assert 1 <= out.num_points <= M
    assert torch.equal(out.positions[0], pts.positions[0][keep]) or out.num_points == M
    # applying it again changes nothing (the adaptive thinning: only without the other tests, whose drops
    # can remove the point that carried a block's detail)
    if not budget.adaptive or budget.mode == "off":
        assert apply_budget(out, budget).num_points == out.num_points
    conf_ok = pts.confidence[0] >= budget.min_confidence if budget.thresholds else torch.ones(M, dtype=torch.bool)
    grid_ok = keep_mask(pts, PointBudget(grid_step=budget.grid_step, detail_depth=budget.detail_depth,
                                         detail_color=budget.detail_color))[0]
    # the adaptive thinning keeps a superset of plain stride 8 and a subset of everything
    assert bool((keep_mask(pts, PointBudget(grid_step=budget.grid_step))[0] <= grid_ok).all())
    if int((conf_ok & grid_ok).sum()) == 0:
        return  # the one-point fallback
    # nothing that passes the thresholds is dropped except as a duplicate, and the first view has none
    dropped = torch.nonzero(conf_ok & grid_ok & ~keep).flatten().tolist()
    if not budget.merges:
        assert not dropped
    for m in dropped:
        assert int(pts.source_view[0, m]) > 0
        assert _covered(pts, keep, m, budget.merge_tolerance)
