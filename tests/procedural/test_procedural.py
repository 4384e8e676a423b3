"""The procedural generator: determinism, multi-view-consistent GT depth, valid cameras per regime,
near/far, images, the photo-folder and Scene writers."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from pointweave.cameras import Cameras, camera_centres, project, unproject_depth
from pointweave.images import load_image
from pointweave.scene import Scene, validate_pose
from synth.scenes import (
    REGIMES,
    PhotometricConfig,
    ProceduralConfig,
    Sample,
    generate_sample,
    near_far_from_depth,
    write_photo_folder,
    write_scene,
)

SMALL = (24, 32)


def regime_cfg(regime: str, **kw) -> ProceduralConfig:
    return ProceduralConfig(regime_weights={regime: 1.0}, **kw)


def assert_valid_cameras(sample: Sample, cfg: ProceduralConfig) -> None:
    N = sample.images.shape[0]
    assert sample.K.shape == (N, 3, 3) and sample.w2c.shape == (N, 4, 4)
    for i in range(N):
        validate_pose(sample.w2c[i].numpy(), f"view {i}")  # rigid, det +1, last row 0 0 0 1
    assert torch.all(sample.K[:, 0, 0] > 0) and torch.all(sample.K[:, 1, 1] > 0)
    H, W = cfg.size
    fov_x, _ = Cameras(sample.K.double(), sample.w2c, H, W).fov_degrees()
    lo, hi = cfg.fov_range_deg
    assert torch.all(fov_x >= lo - 1e-3) and torch.all(fov_x <= hi + 1e-3), fov_x  # K is float32


def reprojection_agreement(sample: Sample, i: int, j: int) -> tuple[float, float, int]:
    """Unproject view i's GT depth and project it into view j. Returns the fraction of landed points
    whose depth lies within view j's depths around that pixel (3x3, 1 % slack), the fraction lying
    clearly *in front* of every surface there (impossible for consistent depth), and how many landed."""
    H, W = sample.depth.shape[-2:]
    depth_i = sample.depth[i].double()
    points = unproject_depth(depth_i, sample.K[i].double(), sample.w2c[i])[depth_i > 0]
    pixels, z = project(points, sample.K[j].double(), sample.w2c[j])
    u, v = pixels[:, 0], pixels[:, 1]
    inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    depth_j = sample.depth[j].double()
    seen_j = torch.where(depth_j > 0, depth_j, torch.full_like(depth_j, float("inf")))
    local_min = -F.max_pool2d(-seen_j[None, None], 3, 1, 1)[0, 0]
    local_max = F.max_pool2d(depth_j[None, None], 3, 1, 1)[0, 0]
    rows, cols = v[inside].long(), u[inside].long()
    lo, hi, z = local_min[rows, cols], local_max[rows, cols], z[inside]
    seen = torch.isfinite(lo)
    if int(seen.sum()) == 0:
        return 1.0, 0.0, 0
    lo, hi, z = lo[seen], hi[seen], z[seen]
    close = (z >= lo * 0.99) & (z <= hi * 1.01)
    return float(close.double().mean()), float((z < lo * 0.95).double().mean()), int(z.numel())


def test_same_seed_same_sample_and_seeds_differ():
    cfg = ProceduralConfig(size=SMALL)
    a, b, c = generate_sample(5, cfg), generate_sample(5, cfg), generate_sample(6, cfg)
    for field in ("images", "depth", "K", "w2c", "near", "far"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field
    assert a.regime == b.regime and a.context_idx == b.context_idx
    assert not torch.equal(a.images, c.images)


@pytest.mark.parametrize("regime", REGIMES)
def test_depth_is_multiview_consistent(regime):
    cfg = regime_cfg(regime, size=(48, 64), num_context=2, num_target=1, supersample=1)
    checked = 0
    for seed in range(3):
        sample = generate_sample(seed, cfg)
        for i, j in ((0, 1), (1, 2), (0, 2)):
            close, in_front, landed = reprojection_agreement(sample, i, j)
            if landed < 200:
                continue
            checked += 1
            # Most points agree to 1 % (wide orbits hide up to half of an object); the rest are
            # occluded in j and so lie behind its surface, never in front of it.
            assert close > 0.5, (regime, seed, i, j, close)
            assert in_front < 0.03, (regime, seed, i, j, in_front)
    assert checked >= 3


def test_consistency_check_catches_wrong_depth():
    """The check above is not vacuous: depth maps 10 % off fail it."""
    sample = generate_sample(1, regime_cfg("walk", size=(48, 64), supersample=1))
    close, in_front, _ = reprojection_agreement(sample, 0, 2)
    good = sample.depth[0].clone()
    sample.depth[0] = good * 1.1
    close_far, _, _ = reprojection_agreement(sample, 0, 2)
    sample.depth[0] = good * 0.9
    close_near, in_front_near, _ = reprojection_agreement(sample, 0, 2)
    assert close > 0.75 and in_front < 0.03
    assert close_far < 0.3 and close_near < 0.3 and in_front_near > 0.5


@pytest.mark.parametrize("regime", REGIMES)
def test_every_regime_gives_valid_views(regime):
    cfg = regime_cfg(regime, size=SMALL, num_context=3, num_target=2)
    for seed in range(3):
        s = generate_sample(seed, cfg)
        assert s.regime == regime
        assert s.images.shape == (5, 3, *SMALL) and s.depth.shape == (5, *SMALL)
        assert sorted(s.context_idx + s.target_idx) == list(range(5))
        assert s.context_idx[0] == 0 and s.context_idx[-1] == 4  # contexts bound the gap
        assert_valid_cameras(s, cfg)
        assert 0.0 <= float(s.images.min()) and float(s.images.max()) <= 1.0
        assert float(s.images.std()) > 0.01  # not a constant image
        valid = s.depth > 0
        assert valid.float().mean() > 0.05
        for v in range(5):
            d = s.depth[v][valid[v]]
            assert float(s.near[v]) > 0 and torch.all(d > s.near[v]) and torch.all(d < s.far[v])


@pytest.mark.parametrize("regime", ["orbit", "turntable"])
def test_ring_cameras_converge_on_the_object(regime):
    """Object-centric rings: the optical axes meet (least squares) in front of every camera, inside
    each view's near/far range, and the object is seen around the image centre."""
    cfg = regime_cfg(regime, size=(32, 32), num_context=3, num_target=0, orbit_span_deg=(30.0, 60.0))
    for seed in range(4):
        s = generate_sample(seed, cfg)
        c2w = torch.linalg.inv(s.w2c)
        centres, axes = c2w[:, :3, 3], c2w[:, :3, 2]
        # Point closest to all axes: sum_i (I - a a^T) (x - c_i) = 0.
        P = torch.eye(3, dtype=torch.float64) - axes[:, :, None] * axes[:, None, :]
        meet = torch.linalg.solve(P.sum(0), (P @ centres[:, :, None]).sum(0))[:, 0]
        _, z = project(meet[None].expand(3, 1, 3), s.K.double(), s.w2c)
        assert torch.all(z[:, 0] > s.near.double()) and torch.all(z[:, 0] < s.far.double()), seed
        assert (s.depth[:, 8:24, 8:24] > 0).float().mean() > 0.1, seed


def test_walk_targets_lie_between_contexts():
    cfg = regime_cfg("walk", size=SMALL, num_context=2, num_target=3, photometric=PhotometricConfig())
    for seed in range(4):
        s = generate_sample(seed, cfg)
        centres = camera_centres(s.w2c)
        a, b = centres[s.context_idx[0]], centres[s.context_idx[-1]]
        gap = float((b - a).norm())
        for t in s.target_idx:
            along = float(torch.dot(centres[t] - a, b - a) / gap ** 2)
            assert -0.05 <= along <= 1.05


def test_fov_range_is_respected_at_the_extremes():
    for fov_range in ((10.0, 10.5), (99.0, 100.0)):
        cfg = ProceduralConfig(size=SMALL, fov_range_deg=fov_range)
        for seed in range(3):
            assert_valid_cameras(generate_sample(seed, cfg), cfg)


def test_config_rejects_nonsense():
    with pytest.raises(ValueError):
        ProceduralConfig(regime_weights={"moonwalk": 1.0})
    with pytest.raises(ValueError):
        ProceduralConfig(fov_range_deg=(100.0, 10.0))
    with pytest.raises(ValueError):
        ProceduralConfig(num_context=0)


def test_sample_round_trips_through_weights_only_torch_load():
    s = generate_sample(3, ProceduralConfig(size=SMALL))
    buffer = io.BytesIO()
    torch.save(s.to_dict(), buffer)
    buffer.seek(0)
    back = Sample.from_dict(torch.load(buffer, weights_only=True))
    assert torch.equal(back.images, s.images) and torch.equal(back.w2c, s.w2c)
    assert back.context_idx == s.context_idx and back.regime == s.regime and back.seed == 3


def test_near_far_from_depth():
    depth = np.zeros((10, 10), np.float32)
    assert near_far_from_depth(depth) is None
    depth[2:8, 2:8] = np.linspace(1.0, 4.0, 36).reshape(6, 6)
    near, far = near_far_from_depth(depth)
    assert near < 1.0 and far > 4.0 and far > 1.5 * near


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), fov_lo=st.floats(10.0, 90.0), width=st.floats(0.0, 40.0),
       regime=st.sampled_from(REGIMES))
def test_properties_over_seeds(seed, fov_lo, width, regime):
    cfg = ProceduralConfig(size=(16, 20), fov_range_deg=(fov_lo, min(fov_lo + width, 100.0)),
                           regime_weights={regime: 1.0}, supersample=1)
    s = generate_sample(seed, cfg)
    assert_valid_cameras(s, cfg)
    assert torch.isfinite(s.depth).all() and (s.depth >= 0).all()
    assert 0.0 <= float(s.images.min()) and float(s.images.max()) <= 1.0
    valid = s.depth > 0
    for v in range(s.images.shape[0]):
        assert torch.all(s.depth[v][valid[v]] > s.near[v]) and torch.all(s.depth[v][valid[v]] < s.far[v])
        assert float(s.far[v]) > float(s.near[v]) > 0


def test_photo_folder_writes_readable_distinct_jpegs(tmp_path):
    out = tmp_path / "photos"
    paths = write_photo_folder(0, out, num_photos=4, size=(48, 64))
    files = sorted(out.iterdir())
    assert [p.name for p in files] == [p.name for p in paths] and len(files) == 4
    assert all(p.suffix == ".jpg" for p in files)
    images = [load_image(p) for p in files]
    assert all(img.shape == (48, 64, 3) and img.std() > 0.02 for img in images)
    assert np.abs(images[0] - images[-1]).mean() > 0.01  # the camera moved
    (tmp_path / "plain").mkdir()
    assert out.stat().st_mode == (tmp_path / "plain").stat().st_mode  # not mkdtemp's owner-only mode


def test_write_scene_round_trips(tmp_path):
    cfg = ProceduralConfig(size=SMALL)
    scene = write_scene(4, tmp_path / "scene", cfg, num_views=5)
    again = Scene.load(tmp_path / "scene")
    sample = generate_sample(4, dataclasses.replace(cfg, num_context=2, num_target=3))
    assert len(again) == 5 and again.provenance["importer"] == "procedural"
    np.testing.assert_allclose(again.w2c_array(), sample.w2c.numpy(), atol=1e-12)
    depth = np.load(tmp_path / "scene" / scene.views[2].depth)
    np.testing.assert_array_equal(depth, sample.depth[2].numpy())
    np.testing.assert_allclose(again.load_image(1), sample.images[1].permute(1, 2, 0).numpy(), atol=1 / 255)
