"""Training batches: exact LagerNVS normalization, pool == on the fly, Scene folders, the loader."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.training.data import (
    LoaderBatchFn,
    PoolDataset,
    ProceduralDataset,
    SceneDataset,
    StepSampler,
    build_pool,
    collate,
    example_from_sample,
    flip_example,
    procedural_batch_fn,
)
from pointweave.cameras import camera_centres, project, unproject_depth
from pointweave.errors import PointWeaveError
from pointweave.normalize import CAMERA_SCALE_MULTIPLIER
from synth.scenes import ProceduralConfig, Sample, generate_sample, write_scene

CFG = ProceduralConfig(size=(24, 32), num_context=2, num_target=2, supersample=1)


def assert_examples_equal(a, b, atol=0.0):
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, torch.Tensor):
            torch.testing.assert_close(x, y, atol=atol, rtol=0), field.name
        elif field.name != "scale":
            assert x == y, field.name


def test_batch_has_the_model_format_and_exact_normalization():
    ds = ProceduralDataset(CFG)
    batch = collate([ds[i] for i in range(4)])
    B, V, T, (H, W) = 4, 2, 2, CFG.size
    assert batch.context.images.shape == (B, V, 3, H, W)
    assert batch.context.cameras.K.shape == (B, V, 3, 3) and batch.context.cameras.w2c.shape == (B, V, 4, 4)
    assert batch.context.near.shape == (B, V) and batch.context.far.shape == (B, V)
    assert batch.target_cameras.K.shape == (B, T, 3, 3) and batch.target_images.shape == (B, T, 3, H, W)
    assert batch.target_depth.shape == (B, T, H, W) and batch.context_depth.shape == (B, V, H, W)
    assert batch.context.cameras.height == H and batch.target_cameras.width == W
    eye = torch.eye(4).expand(B, 4, 4)
    assert (batch.context.cameras.w2c[:, 0] - eye).abs().max() < 1e-6
    # LagerNVS: the farthest context camera from camera 0 sits at 1 / 1.35.
    centres = camera_centres(batch.context.cameras.w2c.double())
    far = (centres - centres[:, :1]).norm(dim=-1).amax(-1)
    torch.testing.assert_close(far, torch.full((B,), 1 / CAMERA_SCALE_MULTIPLIER, dtype=torch.float64))
    assert batch.item_ids == [0, 1, 2, 3] and len(batch.regimes) == 4


def test_normalized_depth_stays_consistent_with_normalized_cameras():
    """Depth, near and far divided by the same scale as the translations: GT depth of context view 0
    lands on context view 1's depth in the normalized frame (not true for unscaled depth)."""
    cfg = dataclasses.replace(CFG, size=(48, 64), regime_weights={"walk": 1.0})
    for seed in range(3):
        e = example_from_sample(generate_sample(seed, cfg))
        valid = e.context_depth[0] > 0
        assert torch.all(e.context_depth[0][valid] > e.context_near[0])
        assert torch.all(e.context_depth[0][valid] < e.context_far[0])

        assert _agreement(e, e.context_depth[0]) > 0.6
        if abs(e.scale - 1) > 0.2:
            assert _agreement(e, e.context_depth[0] * e.scale) < 0.3


def _agreement(e, depth0) -> float:
    """Fraction of context view 0's depth pixels that land on context view 1's depth (3 %)."""
    valid = e.context_depth[0] > 0
    pts = unproject_depth(depth0.double(), e.context_K[0].double(), e.context_w2c[0].double())[valid]
    pix, z = project(pts, e.context_K[1].double(), e.context_w2c[1].double())
    H, W = depth0.shape
    ok = (z > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < W) & (pix[:, 1] >= 0) & (pix[:, 1] < H)
    d1 = e.context_depth[1].double()[pix[ok, 1].long(), pix[ok, 0].long()]
    return float(((z[ok] - d1).abs() < 0.03 * d1).double().mean())


def similarity_of_world(sample: Sample, Q: torch.Tensor, b: torch.Tensor, s: float) -> Sample:
    """The same capture in a world moved by ``X' = s (Q X + b)``."""
    w2c = sample.w2c.clone()
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    w2c[:, :3, :3] = R @ Q.T
    w2c[:, :3, 3] = s * (t - (R @ Q.T @ b.unsqueeze(-1)).squeeze(-1))
    return dataclasses.replace(sample, w2c=w2c, depth=sample.depth * s, near=sample.near * s, far=sample.far * s)


@settings(max_examples=25, deadline=None)
@given(quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(x * x for x in q) > 0.1),
       shift=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3), log_scale=st.floats(-6, 6),
       seed=st.integers(0, 5))
def test_examples_are_invariant_to_the_world_frame(quat, shift, log_scale, seed):
    from scipy.spatial.transform import Rotation

    sample = _cached_sample(seed)
    Q = torch.from_numpy(Rotation.from_quat(np.array(quat)).as_matrix())
    moved = similarity_of_world(sample, Q, torch.tensor(shift, dtype=torch.float64), float(np.exp(log_scale)))
    a, b = example_from_sample(sample), example_from_sample(moved)
    assert_examples_equal(a, b, atol=2e-4)
    assert b.scale == pytest.approx(a.scale * np.exp(log_scale), rel=1e-6)


_SAMPLES: dict[int, Sample] = {}


def _cached_sample(seed: int) -> Sample:
    if seed not in _SAMPLES:
        _SAMPLES[seed] = generate_sample(seed, ProceduralConfig(size=(12, 16), num_context=3, num_target=1,
                                                                supersample=1))
    return _SAMPLES[seed]


def test_pool_serves_exactly_what_on_the_fly_generates(tmp_path):
    pool_dir = tmp_path / "pool"
    build_pool(pool_dir, CFG, [10, 11, 12], num_workers=1, progress=False)
    files = sorted(pool_dir.glob("*.pt"))
    assert len(files) == 3 and (pool_dir / "pool.json").is_file()
    assert not list(pool_dir.glob(".*partial*"))  # atomic writes leave no temporaries
    torch.load(files[0], weights_only=True)  # plain tensors and types only
    pool = PoolDataset(pool_dir)
    fly = ProceduralDataset(CFG)
    for i, seed in enumerate([10, 11, 12]):
        a, b = pool[i], fly[seed]
        b.item_id = i
        assert_examples_equal(a, b)
    assert pool.sample(3).seed == 10  # ids cycle through the pool
    build_pool(pool_dir, CFG, [10, 13], progress=False)  # resumable: only seed 13 is new
    assert len(list(pool_dir.glob("*.pt"))) == 4


def test_pool_refuses_another_config_and_bad_files(tmp_path):
    pool_dir = tmp_path / "pool"
    build_pool(pool_dir, CFG, [0], progress=False)
    with pytest.raises(PointWeaveError, match="another ProceduralConfig"):
        build_pool(pool_dir, dataclasses.replace(CFG, size=(32, 32)), [1], progress=False)
    assert json.loads((pool_dir / "pool.json").read_text())["config"]["size"] == [24, 32]
    (pool_dir / "0000000099.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(PointWeaveError, match="unreadable pool file"):
        PoolDataset(pool_dir).sample(1)
    with pytest.raises(PointWeaveError, match="no pool files"):
        PoolDataset(tmp_path / "empty")


def test_parallel_pool_build_matches_serial(tmp_path):
    build_pool(tmp_path / "a", CFG, [3, 4], num_workers=1, progress=False)
    build_pool(tmp_path / "b", CFG, [3, 4], num_workers=2, progress=False)
    for name in ("0000000003.pt", "0000000004.pt"):
        a = torch.load(tmp_path / "a" / name, weights_only=True)
        b = torch.load(tmp_path / "b" / name, weights_only=True)
        assert torch.equal(a["images_u8"], b["images_u8"]) and torch.equal(a["depth"], b["depth"])


def test_scene_folder_dataset(tmp_path):
    write_scene(2, tmp_path / "scene", ProceduralConfig(size=(30, 40), supersample=1), num_views=8)
    ds = SceneDataset([tmp_path / "scene"], size=(24, 24), num_context=2, num_target=2, gap=(3, 6), seed=1)
    batch = collate([ds[i] for i in range(3)])
    assert batch.context.images.shape == (3, 2, 3, 24, 24) and batch.target_images.shape == (3, 2, 3, 24, 24)
    assert (batch.context.cameras.w2c[:, 0] - torch.eye(4)).abs().max() < 1e-6
    assert batch.context_depth.shape == (3, 2, 24, 24) and batch.target_depth.shape == (3, 2, 24, 24)
    valid = batch.context_depth > 0
    near = batch.context.near[..., None, None].expand_as(batch.context_depth)
    assert torch.all(batch.context_depth[valid] > near[valid])
    for i in range(3):
        context, targets = ds.pick_views(ds.scenes[0], np.random.default_rng([1, i]))
        assert 3 <= context[-1] - context[0] <= 6
        assert all(context[0] <= t <= context[-1] for t in targets)
    again = ds[1]
    assert torch.equal(again.context_images, batch.context.images[1])  # item = function of its id
    mirrored = SceneDataset([tmp_path / "scene"], size=(24, 24), num_context=2, num_target=2, gap=(3, 6), seed=1,
                            flip_probability=1.0)[1]
    assert torch.equal(mirrored.context_images, again.context_images.flip(-1))


def test_step_sampler_follows_the_trainers_ids():
    sampler = StepSampler(offset=1000, global_batch=8, rank=1, world=2, start_step=3, num_steps=2)
    assert list(sampler) == [[1028, 1029, 1030, 1031], [1036, 1037, 1038, 1039]]
    assert sampler.step_of([1036, 1037, 1038, 1039]) == 4
    with pytest.raises(ValueError):
        StepSampler(0, 5, world=2)


def test_loader_batch_fn_with_a_worker_matches_in_process():
    ds = ProceduralDataset(CFG)
    sampler = StepSampler(offset=50, global_batch=2)
    fn = LoaderBatchFn(ds, sampler, num_workers=1)
    for step in (0, 1, 5):  # step 5 is off the prefetched sequence: the workers restart there
        ids = sampler.ids(step)
        got = fn(ids)
        want = collate([ds[i] for i in ids])
        assert got.item_ids == ids
        assert torch.equal(got.context.images, want.context.images)
        assert torch.equal(got.target_cameras.w2c, want.target_cameras.w2c)
    odd = fn([7, 9])  # not a step's ids at all: computed in process
    assert odd.item_ids == [7, 9]


def test_flipped_examples_keep_exact_geometry():
    cfg = dataclasses.replace(CFG, size=(48, 64), regime_weights={"walk": 1.0})
    e = example_from_sample(generate_sample(2, cfg))
    f = flip_example(e)
    assert torch.equal(f.context_images[..., 0], e.context_images[..., -1])
    assert (f.context_w2c[0] - torch.eye(4)).abs().max() < 1e-6  # still the identity
    det = torch.linalg.det(f.context_w2c[:, :3, :3])
    torch.testing.assert_close(det, torch.ones_like(det))
    assert torch.all(f.context_K[:, 0, 0] > 0)
    # Depth of flipped view 0 lands on flipped view 1's depth, as it did before flipping.
    assert _agreement(f, f.context_depth[0]) == pytest.approx(_agreement(e, e.context_depth[0]), abs=0.05)
    assert _agreement(f, f.context_depth[0]) > 0.6
    assert_examples_equal(flip_example(f), e, atol=1e-6)


def test_procedural_batch_fn_from_a_pool(tmp_path):
    sampler = StepSampler(offset=100, global_batch=2)
    fn = procedural_batch_fn(CFG, sampler, pool_dir=tmp_path / "pool", pool_size=3, num_workers=0)
    assert len(list((tmp_path / "pool").glob("*.pt"))) == 3
    first, again = fn(sampler.ids(0)), fn(sampler.ids(0))
    assert torch.equal(first.context.images, again.context.images)
    assert first.context.images.shape == (2, 2, 3, *CFG.size)


def test_scene_dataset_redraws_coincident_context_cameras(tmp_path):
    from pointweave.scene import Scene

    write_scene(5, tmp_path / "scene", ProceduralConfig(size=(16, 16), supersample=1), num_views=3)
    scene = Scene.load(tmp_path / "scene")
    scene.views[1].w2c = scene.views[0].w2c.copy()  # views 0 and 1 taken from the same spot
    scene.save()
    ds = SceneDataset([tmp_path / "scene"], size=(16, 16), num_context=2, num_target=0, gap=(1, 2))
    for i in range(12):
        e = ds[i]
        centres = camera_centres(e.context_w2c.double())
        assert (centres[1] - centres[0]).norm() > 0.1


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), num_context=st.integers(1, 4), num_target=st.integers(0, 3),
       regime=st.sampled_from(["walk", "orbit", "turntable", "forward"]))
def test_collated_cameras_are_exactly_normalized_for_any_seed(seed, num_context, num_target, regime):
    cfg = ProceduralConfig(size=(12, 16), num_context=num_context, num_target=num_target, supersample=1,
                           regime_weights={regime: 1.0})
    batch = collate([example_from_sample(generate_sample(seed + k, cfg)) for k in range(2)])
    w2c = batch.context.cameras.w2c.double()
    assert (w2c[:, 0] - torch.eye(4, dtype=torch.float64)).abs().max() < 1e-6
    rot = torch.cat([w2c, batch.target_cameras.w2c.double()], 1)[..., :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand_as(rot)
    assert (rot.transpose(-1, -2) @ rot - eye).abs().max() < 1e-5
    if num_context > 1:
        centres = camera_centres(w2c)
        farthest = (centres - centres[:, :1]).norm(dim=-1).amax(-1)
        torch.testing.assert_close(farthest, torch.full_like(farthest, 1 / CAMERA_SCALE_MULTIPLIER))
    assert torch.all(batch.context.far > batch.context.near) and torch.all(batch.context.near > 0)
    assert batch.target_images.shape[1] == num_target
