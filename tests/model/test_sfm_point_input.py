"""SfM points as a backbone input (issue #17): rasterizing, Scene points, the cpu-sparse preset, training data."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.training.data import Example, collate, flip_example
from pipelines.training.sparse_aug import SparseAugment, SparseDepthDataset, simulate_sparse_depth, thin_sparse_depth
from pipelines.training.train import TrainConfig, param_groups
from pointweave.checkpoint import save_checkpoint
from pointweave.errors import SceneError
from pointweave.model import PointWeave
from pointweave.model.synthetic import toy_views
from pointweave.presets import get_preset
from pointweave.scene import Scene, View
from pointweave.scene_points import POINTS_FILE, load_view_points, read_points_npz, write_points_npz
from pointweave.sparse_depth import rasterize_sparse_depth
from pointweave.views import prepare_views

_SCRIPT = Path(__file__).parents[2] / "scripts" / "grow_preset.py"
_SPEC = importlib.util.spec_from_file_location("grow_preset_sparse", _SCRIPT)
grow_preset = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(grow_preset)


def _camera(f: float = 50.0, size: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]], dtype=torch.float64)
    return K, torch.eye(4, dtype=torch.float64)


# ------------------------------------------------------------------ rasterizing
def test_rasterize_puts_each_point_in_its_pixel_and_keeps_the_nearest():
    K, w2c = _camera()
    points = torch.tensor([[0.0, 0.0, 2.0],     # principal point: pixel (32, 32)
                           [0.0, 0.0, 1.5],     # same pixel, nearer: kept
                           [0.02, 0.0, 1.0],    # u = 32 + 50 * 0.02 = 33.0 -> pixel column 33
                           [0.0, 0.0, -1.0],    # behind the camera
                           [10.0, 0.0, 1.0],    # outside the image
                           [float("nan"), 0.0, 1.0]], dtype=torch.float64)
    depth = rasterize_sparse_depth(points, K, w2c, 64, 64)
    assert depth.shape == (64, 64) and depth.dtype == torch.float32
    assert depth[32, 32] == pytest.approx(1.5)
    assert depth[32, 33] == pytest.approx(1.0)
    assert int((depth > 0).sum()) == 2
    assert not bool(rasterize_sparse_depth(torch.zeros(0, 3), K, w2c, 8, 8).any())


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300), log_scale=st.floats(-4, 4),
       f=st.floats(5.0, 500.0))
def test_rasterized_depth_is_the_nearest_projecting_point_at_any_scale(seed, n, log_scale, f):
    g = torch.Generator().manual_seed(seed)
    scale = 10.0 ** log_scale
    K, w2c = _camera(f, 32)
    points = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([4.0, 4.0, 6.0])
    points[:, 2] += 3.0  # some in front, some behind
    points = points * scale
    w2c[:3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64) * scale
    depth = rasterize_sparse_depth(points, K, w2c, 32, 32)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    col, row = torch.floor(uv[:, 0]).long(), torch.floor(uv[:, 1]).long()
    inside = (cam[:, 2] > 0) & (col >= 0) & (col < 32) & (row >= 0) & (row < 32)
    expected = torch.zeros(32, 32, dtype=torch.float64)
    for i in torch.nonzero(inside).flatten().tolist():
        z = cam[i, 2]
        if expected[row[i], col[i]] == 0 or z < expected[row[i], col[i]]:
            expected[row[i], col[i]] = z
    assert torch.equal(depth > 0, expected > 0)
    assert torch.allclose(depth.double(), expected, rtol=1e-6, atol=0)


# ------------------------------------------------------------------ Scene points
def _scene_with_points(tmp_path: Path, size: int = 64) -> tuple[Scene, np.ndarray]:
    """Two views of a fronto-parallel plane at z = 4 (world = camera 0), points observed by both."""
    import cv2

    (tmp_path / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    K = np.array([[60.0, 0, size / 2], [0, 60.0, size / 2], [0, 0, 1]])
    views = []
    for i, x in enumerate((0.0, 0.3)):
        w2c = np.eye(4)
        w2c[0, 3] = -x
        cv2.imwrite(str(tmp_path / "images" / f"v{i}.png"), (rng.random((size, size, 3)) * 255).astype(np.uint8))
        views.append(View(f"v{i}", f"images/v{i}.png", size, size, K, w2c, 1.0, 10.0))
    scene = Scene(tmp_path, views, {"importer": "test"})
    scene.save(tmp_path)
    xyz = np.c_[rng.uniform(-1.5, 1.5, (50, 2)), np.full(50, 4.0)]
    write_points_npz(tmp_path / POINTS_FILE, xyz, [np.arange(50), np.arange(25)])
    return Scene.load(tmp_path), xyz


def test_points_file_round_trip_and_malformed_files_fail_naming_the_file(tmp_path):
    xyz = np.arange(12.0).reshape(4, 3)
    write_points_npz(tmp_path / "p.npz", xyz, [np.array([0, 2]), np.array([], np.int64), np.array([3])])
    back, observed = read_points_npz(tmp_path / "p.npz")
    assert np.allclose(back, xyz) and [o.tolist() for o in observed] == [[0, 2], [], [3]]
    np.savez(tmp_path / "bad.npz", xyz=xyz, counts=np.array([2]), indices=np.array([0, 9]))
    with pytest.raises(SceneError, match="bad.npz: inconsistent sparse points"):
        read_points_npz(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(SceneError, match="junk.npz: unreadable sparse points"):
        read_points_npz(tmp_path / "junk.npz")


def test_scene_points_are_keyed_by_view_name_and_follow_selection(tmp_path):
    scene, xyz = _scene_with_points(tmp_path)
    points = load_view_points(tmp_path)
    assert set(points) == {"v0", "v1"} and len(points["v0"]) == 50 and len(points["v1"]) == 25
    ctx, _, sim = prepare_views(scene.select([1, 0]), [0, 1], None, size=(64, 64))
    sparse = ctx.sparse_depth
    assert sparse.shape == (1, 2, 64, 64)
    # view order follows the selection: the first context view is v1 (25 points), the second v0 (50)
    assert 0 < int((sparse[0, 0] > 0).sum()) <= 25 < int((sparse[0, 1] > 0).sum()) <= 50
    # plane at world z = 4: z-depth 4 in both cameras, divided by the normalization's scale
    assert torch.allclose(sparse[sparse > 0], torch.tensor(4.0 / sim.scale), rtol=1e-5)
    off, _, _ = prepare_views(scene, [0, 1], None, size=(64, 64), sparse_points=False)
    assert off.sparse_depth is None


def test_a_scene_without_points_gives_no_sparse_depth(tmp_path):
    scene, _ = _scene_with_points(tmp_path)
    (tmp_path / POINTS_FILE).unlink()
    ctx, _, _ = prepare_views(Scene.load(tmp_path), [0, 1], None, size=(64, 64))
    assert ctx.sparse_depth is None


# ------------------------------------------------------------------ the cpu-sparse preset
@pytest.fixture(scope="module")
def grown(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("grow")
    torch.manual_seed(3)
    source = PointWeave(get_preset("cpu"))
    with torch.no_grad():
        for name, p in source.named_parameters():
            if name.endswith((".beta", ".gamma")):
                p.normal_(0, 0.5)
    save_checkpoint(tmp / "cpu.pt", source.state_dict(), "cpu", get_preset("cpu").to_dict())
    model, cfg, new = grow_preset.grow(tmp / "cpu.pt", "cpu-sparse")
    return source.eval(), model.eval(), cfg, new


def _with_points(ctx, seed: int = 0, share: float = 0.1):
    """The toy context with a sparse depth map: the model's own scale of depths at a share of pixels."""
    g = torch.Generator().manual_seed(seed)
    B, V, _, H, W = ctx.images.shape
    mid = (ctx.near * ctx.far).sqrt()[..., None, None]
    depth = mid * (0.8 + 0.4 * torch.rand(B, V, H, W, generator=g))
    keep = torch.rand(B, V, H, W, generator=g) < share
    return dataclasses.replace(ctx, sparse_depth=torch.where(keep, depth, torch.zeros_like(depth)))


def test_grown_sparse_model_renders_exactly_as_its_source_with_or_without_points(grown):
    source, model, cfg, new = grown
    assert cfg.name == "cpu-sparse" and cfg.backbone.sparse_depth_input
    assert sorted(new) == sorted(f"backbone.{m}.{p}" for m in ("sparse_features", "sparse_logits")
                                 for p in ("weight", "bias"))
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=1)
    with torch.no_grad():
        ref = source.render(source.encode(ctx), tgt[:, 0]).image
        without = model.render(model.encode(ctx), tgt[:, 0]).image
        with_points = model.render(model.encode(_with_points(ctx)), tgt[:, 0]).image
    assert torch.allclose(ref, without, atol=1e-6) and torch.allclose(ref, with_points, atol=1e-6)


def test_trained_sparse_input_moves_depth_only_where_points_are_given(grown):
    _, model, _, _ = grown
    model = PointWeave(model.cfg).eval()
    model.load_state_dict(grown[1].state_dict())
    with torch.no_grad():
        for conv in (model.backbone.sparse_features, model.backbone.sparse_logits):
            conv.weight.normal_(0, 0.3)
    ctx, tgt = toy_views(height=32, width=32, targets=1, seed=2)
    with torch.no_grad():
        none = model.encode(ctx)  # a scene without points runs, as an all-zero map does
        zeros = model.encode(dataclasses.replace(ctx, sparse_depth=torch.zeros(1, 2, 32, 32)))
        some = model.encode(_with_points(ctx))
        image = model.render(none, tgt[:, 0]).image
    assert torch.isfinite(image).all()
    assert torch.equal(none.depths, zeros.depths)
    assert not torch.allclose(none.depths, some.depths)


def test_sparse_prior_peaks_at_the_points_candidate_and_is_zero_elsewhere(grown):
    backbone = grown[1].backbone
    D = backbone.cfg.num_depth_candidates
    near, far = torch.tensor([[1.0, 1.0]]), torch.tensor([[100.0, 100.0]])
    sparse = torch.zeros(1, 2, 16, 16)
    sparse[0, 0, 5, 6] = 10.0  # log sampling: τ = 0.5 between 1 and 100
    sparse[0, 0, 4, 7] = 50.0  # the same 4x4 cell (1, 1), farther: the nearest wins
    sparse[0, 1, 0, 0] = 1e9  # beyond far: clamped to the last candidate
    prior = backbone.sparse_prior(sparse, near, far, (1, 2, 16, 16))
    assert prior.shape == (2, D + 1, 4, 4)
    assert prior[0, D, 1, 1] == 1 and prior[0, D].sum() == 1 and prior[1, D, 0, 0] == 1
    peak = prior[0, :D, 1, 1]
    assert int(peak.argmax()) in ((D - 1) // 2, D // 2)
    assert int(prior[1, :D, 0, 0].argmax()) == D - 1
    assert prior[0, :D].sum() == pytest.approx(float(peak.sum()))  # nothing outside the cell
    assert not backbone.sparse_prior(None, near, far, (1, 2, 16, 16)).any()


# ------------------------------------------------------------------ training data
def _example(V: int = 2, H: int = 32, W: int = 32, seed: int = 0) -> Example:
    g = torch.Generator().manual_seed(seed)
    depth = 1.0 + 3.0 * torch.rand(V, H, W, generator=g)
    return Example(context_images=torch.rand(V, 3, H, W, generator=g), context_K=torch.eye(3).expand(V, 3, 3),
                   context_w2c=torch.eye(4).expand(V, 4, 4), context_near=torch.full((V,), 0.5),
                   context_far=torch.full((V,), 8.0), context_depth=depth, target_images=torch.zeros(0, 3, H, W),
                   target_K=torch.zeros(0, 3, 3), target_w2c=torch.zeros(0, 4, 4), target_near=torch.zeros(0),
                   target_far=torch.zeros(0), target_depth=None, scale=1.0, regime="test", item_id=seed)


class _Items(torch.utils.data.Dataset):
    def __getitem__(self, i):
        return _example(seed=int(i))

    def __len__(self):
        return 100


def test_simulated_points_sit_on_the_true_depth_at_the_asked_density():
    e = _example(H=64, W=64)
    aug = SparseAugment(density=(0.02, 0.02), noise=0.0, outliers=0.0)
    sparse = simulate_sparse_depth(e.context_depth, e.context_near, e.context_far, aug, np.random.default_rng(1))
    hit = sparse > 0
    assert [int(hit[v].sum()) for v in range(2)] == [round(0.02 * 64 * 64)] * 2
    assert torch.allclose(sparse[hit], e.context_depth[hit])
    wild = SparseAugment(density=(0.05, 0.05), noise=0.0, outliers=1.0)
    far_off = simulate_sparse_depth(e.context_depth, e.context_near, e.context_far, wild, np.random.default_rng(1))
    vals = far_off[far_off > 0]
    assert (vals >= 0.5 - 1e-5).all() and (vals <= 8.0 + 1e-5).all()
    assert not torch.allclose(vals, e.context_depth[far_off > 0])


@settings(max_examples=30, deadline=None)
@given(keep_min=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_thinning_only_removes_points(keep_min, seed):
    sparse = simulate_sparse_depth(*(lambda e: (e.context_depth, e.context_near, e.context_far))(_example()),
                                   SparseAugment(), np.random.default_rng(seed))
    thin = thin_sparse_depth(sparse, SparseAugment(drop_all=0.0, keep_min=keep_min), np.random.default_rng(seed))
    kept = thin > 0
    assert torch.equal(thin[kept], sparse[kept]) and int(kept.sum()) <= int((sparse > 0).sum())
    assert thin_sparse_depth(sparse, SparseAugment(drop_all=1.0), np.random.default_rng(seed)) is None
    full = thin_sparse_depth(sparse, SparseAugment(drop_all=0.0, keep_min=1.0), np.random.default_rng(seed))
    assert torch.equal(full, sparse)


def test_sparse_dataset_is_a_function_of_the_item_id_and_batches_points():
    ds = SparseDepthDataset(_Items(), SparseAugment(drop_all=0.5))
    a, b = ds[7], ds[7]
    assert (a.context_sparse is None) == (b.context_sparse is None)
    if a.context_sparse is not None:
        assert torch.equal(a.context_sparse, b.context_sparse)
    items = [ds[i] for i in range(12)]
    dropped = [e.context_sparse is None for e in items]
    assert any(dropped) and not all(dropped)
    batch = collate(items)
    assert batch.context.sparse_depth.shape == (12, 2, 32, 32)
    for i, e in enumerate(items):  # an item without points is all zeros in the batch
        assert bool(batch.context.sparse_depth[i].any()) == (e.context_sparse is not None)
    with pytest.raises(ValueError, match="drop_all"):
        SparseAugment(drop_all=1.5)


def test_flip_mirrors_the_sparse_depth_with_the_image():
    e = dataclasses.replace(_example(), context_sparse=torch.arange(2 * 32 * 32.0).view(2, 32, 32))
    flipped = flip_example(e)
    assert torch.equal(flipped.context_sparse, e.context_sparse.flip(-1))


def test_sparse_convolutions_get_their_own_learning_rate_when_asked(grown):
    model = grown[1]
    groups = {g["name"]: g for g in param_groups(model, TrainConfig(lr_backbone=1e-4, lr_sparse=1e-3))}
    assert groups["sparse"]["lr"] == 1e-3 and len(groups["sparse"]["params"]) == 4
    assert sum(len(g["params"]) for g in groups.values()) == len(list(model.parameters()))
    plain = {g["name"] for g in param_groups(model, TrainConfig())}
    assert plain == {"backbone", "renderer"}


def test_evaluation_rasterizes_points_only_for_a_model_that_reads_them(tmp_path, monkeypatch):
    from pipelines.evaluation import evaluate as evaluate_module
    from pipelines.evaluation.evaluate import EvalConfig, evaluate_scene

    _scene_with_points(tmp_path)
    scene = Scene.load(tmp_path)
    asked = []
    real = evaluate_module.prepare_with_support

    def spy(*args, **kwargs):
        asked.append(kwargs.get("sparse_points"))
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate_module, "prepare_with_support", spy)
    index = {"0000": {"context": [0, 1], "target": [1]}}  # the Scene has two views
    cfg = EvalConfig(size=(64, 64), methods=("model",))
    for preset, reads in (("cpu", False), ("cpu-sparse", True)):
        model = PointWeave(get_preset(preset)).eval()
        assert model.reads_sparse_depth is reads
        rows = evaluate_scene(model, scene, index, cfg, "toy")
        assert asked[-1] is reads and rows and all(r["psnr"] == r["psnr"] for r in rows)  # rendered, not NaN
