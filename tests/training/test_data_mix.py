"""Mixed real + procedural training data (pipelines.training.data_mix), on small procedural Scenes in tmp_path."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
import torch

from pipelines.training.data import ProceduralDataset, SceneDataset, collate
from pipelines.training.data_mix import (
    MixedDataset,
    PhotometricJitter,
    find_scenes,
    order_scene,
    real_scene_dataset,
    spatial_order,
)
from pointweave.errors import SceneError
from pointweave.scene import Scene
from synth.scenes import ProceduralConfig, write_scene

SIZE = (24, 32)
CFG = ProceduralConfig(size=SIZE, num_context=2, num_target=2, supersample=1)


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("real_scenes")
    for seed in (3, 4):
        write_scene(seed, root / f"scene{seed}", CFG, num_views=6)
    write_scene(5, root / "tiny", CFG, num_views=3)  # too few views: skipped when expanding the folder
    return root


@pytest.fixture(scope="module")
def mixed(scene_root):
    real = real_scene_dataset(find_scenes([scene_root]), size=SIZE, num_context=2, num_target=2)
    return MixedDataset(ProceduralDataset(CFG), real, real_fraction=0.5, seed=1)


def assert_same(a, b):
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, torch.Tensor):
            torch.testing.assert_close(x, y, atol=0, rtol=0)
        else:
            assert x == y, field.name


def test_find_scenes_expands_folders_and_skips_small_ones(scene_root):
    found = find_scenes([scene_root])
    assert [p.name for p in found] == ["scene3", "scene4"]
    assert find_scenes([scene_root / "scene3"]) == [scene_root / "scene3"]
    with pytest.raises(SceneError):
        find_scenes([scene_root / "missing"])


def test_items_have_the_batch_shapes_and_are_finite(mixed):
    ids = [i for i in range(40) if mixed.is_real(i)][:2] + [i for i in range(40) if not mixed.is_real(i)][:2]
    batch = collate([mixed[i] for i in ids])
    H, W = SIZE
    assert batch.context.images.shape == (4, 2, 3, H, W)
    assert batch.target_images.shape == (4, 2, 3, H, W)
    assert batch.target_cameras.K.shape == (4, 2, 3, 3) and batch.context.cameras.w2c.shape == (4, 2, 4, 4)
    assert batch.regimes[:2] == ["real", "real"] and "real" not in batch.regimes[2:]
    for t in (batch.context.images, batch.target_images, batch.context.cameras.w2c, batch.target_cameras.w2c,
              batch.context.near, batch.context.far, batch.scale):
        assert torch.isfinite(t).all()
    assert batch.context.images.min() >= 0 and batch.context.images.max() <= 1
    eye = torch.eye(4).expand(4, 4, 4)
    assert (batch.context.cameras.w2c[:, 0] - eye).abs().max() < 1e-5


def test_items_are_deterministic_per_id(mixed, scene_root):
    again = MixedDataset(ProceduralDataset(CFG),
                         real_scene_dataset(find_scenes([scene_root]), size=SIZE, num_context=2, num_target=2),
                         real_fraction=0.5, seed=1)
    for i in range(6):
        assert_same(mixed[i], again[i])
        assert_same(mixed[i], mixed[i])


def test_real_fraction_over_many_ids(scene_root):
    real = real_scene_dataset(find_scenes([scene_root]), size=SIZE)
    for fraction in (0.0, 0.3, 0.5, 1.0):
        ds = MixedDataset(ProceduralDataset(CFG), real, real_fraction=fraction, seed=0)
        share = np.mean([ds.is_real(i) for i in range(1_000_000, 1_004_000)])
        assert abs(share - fraction) < 0.03, (fraction, share)
    with pytest.raises(ValueError):
        MixedDataset(ProceduralDataset(CFG), None, real_fraction=0.5)


def test_jitter_is_the_same_on_context_and_target_views(scene_root):
    """A view shared by context and target must come out identical, and all views move alike."""
    scene = Scene.load(scene_root / "scene3")
    ds = SceneDataset([scene], size=SIZE, num_context=2, num_target=1)
    plain = ds[7]
    # the target view as a copy of context view 0: one transform for all views keeps them equal
    e = dataclasses.replace(plain, target_images=plain.context_images[:1].clone())
    jitter = PhotometricJitter(brightness=0.2, contrast=0.15, colour=0.05)
    out = jitter.apply(e, np.random.default_rng(0))
    torch.testing.assert_close(out.target_images[0], out.context_images[0], atol=0, rtol=0)
    assert not torch.equal(out.context_images, e.context_images)
    assert torch.isfinite(out.context_images).all() and out.context_images.min() >= 0
    assert out.context_images.max() <= 1
    # the change is one affine map per channel shared by every view (checked where nothing clips)
    gain, contrast, colour = jitter.draw(np.random.default_rng(0))
    for images_in, images_out in ((e.context_images, out.context_images), (e.target_images, out.target_images)):
        for c in range(3):
            x, y = images_in[:, c].flatten(), images_out[:, c].flatten()
            ok = (y > 0.01) & (y < 0.99)
            slope = np.polyfit(x[ok].numpy(), y[ok].numpy(), 1)[0]
            assert slope == pytest.approx(gain * colour[c] * contrast, rel=1e-3)


def test_jitter_is_small_by_default():
    gains = [PhotometricJitter().draw(np.random.default_rng(s)) for s in range(200)]
    assert all(0.75 < g < 1.3 and 0.8 < c < 1.2 and np.all(np.abs(np.log(col)) < 0.13) for g, c, col in gains)


def test_spatial_order_fixes_a_shuffled_path_and_keeps_an_ordered_one():
    t = np.linspace(0, 1, 12)
    line = np.stack([t, 0.1 * np.sin(6 * t), np.zeros_like(t)], axis=1)
    assert spatial_order(line) == list(range(12))
    ring = np.stack([np.cos(2 * np.pi * t[:-1]), np.sin(2 * np.pi * t[:-1]), 0 * t[:-1]], axis=1)
    assert spatial_order(ring) == list(range(11))
    perm = np.random.default_rng(0).permutation(12)
    order = spatial_order(line[perm])
    assert sorted(order) == list(range(12))
    recovered = perm[order].tolist()
    assert recovered in (list(range(12)), list(range(11, -1, -1)))


def test_order_scene_reorders_a_shuffled_scene(scene_root):
    scene = Scene.load(scene_root / "scene3")
    shuffled = scene.select([0, 3, 1, 5, 2, 4])
    ordered = order_scene(shuffled)
    c = ordered.centers()
    assert np.linalg.norm(np.diff(c, axis=0), axis=1).sum() <= np.linalg.norm(
        np.diff(shuffled.centers(), axis=0), axis=1).sum() + 1e-9
    assert order_scene(ordered) is ordered or [v.name for v in order_scene(ordered).views] == \
        [v.name for v in ordered.views]


def test_train_command_builds_the_mix(scene_root):
    from pipelines.cli import train as train_cmd

    parser = argparse.ArgumentParser()
    train_cmd.add_arguments(parser)
    args = parser.parse_args(["--size", "32x24", "--real-scenes", str(scene_root), "--real-fraction", "0.25"])
    ds = train_cmd._dataset(args, tuple(args.size))
    assert isinstance(ds, MixedDataset) and ds.real_fraction == 0.25 and len(ds.real.scenes) == 2
    plain = train_cmd._dataset(parser.parse_args(["--size", "32x24"]), (24, 32))
    assert isinstance(plain, ProceduralDataset)
    assert parser.parse_args([]).real_fraction == 0.5


def test_training_log_keeps_its_columns_when_a_loss_is_missing(tmp_path):
    import csv

    from pipelines.training.train import _append_csv

    path = tmp_path / "log.csv"
    _append_csv(path, {"step": 1, "loss": 0.5, "context_inv_depth_l1": 0.1, "lr": 1e-4})
    _append_csv(path, {"step": 2, "loss": 0.4, "lr": 2e-4})  # an all-real batch: no depth loss
    _append_csv(path, {"step": 3, "loss": 0.3, "context_inv_depth_l1": 0.2, "lr": 3e-4, "extra": 1})
    rows = list(csv.DictReader(path.open()))
    assert [r["lr"] for r in rows] == ["0.0001", "0.0002", "0.0003"]
    assert rows[1]["context_inv_depth_l1"] == "" and rows[2]["context_inv_depth_l1"] == "0.2"
