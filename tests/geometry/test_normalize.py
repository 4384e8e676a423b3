"""LagerNVS normalization: identity, scale, invariance to similarities, and degenerate inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from geometry_strategies import rotations, w2c_matrices
from hypothesis import given
from hypothesis import strategies as st

from pointweave.cameras import camera_centres, project
from pointweave.errors import DegenerateCamerasError
from pointweave.normalize import CAMERA_SCALE_MULTIPLIER, MAX_NORMALIZED_NEAR, Similarity, normalize_poses


def _rig(n: int, seed: int) -> torch.Tensor:
    gen = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        from scipy.spatial.transform import Rotation

        w2c = np.eye(4)
        w2c[:3, :3] = Rotation.from_rotvec(gen.normal(scale=0.4, size=3)).as_matrix()
        w2c[:3, 3] = gen.normal(scale=2.0, size=3)
        out.append(w2c)
    return torch.from_numpy(np.stack(out))


def _move_world(w2c: torch.Tensor, R: np.ndarray, t: np.ndarray, s: float) -> torch.Tensor:
    """Cameras of the same scene after the world moves by X' = s (R X + t)."""
    G = Similarity(torch.from_numpy(R), torch.from_numpy(t), 1.0 / s)
    return G.w2c_to_normalized(w2c)


def test_first_context_is_identity_and_scale_is_lagernvs():
    w2c = _rig(5, 0)
    ctx, tgt, sim = normalize_poses(w2c[:3], w2c[3:])
    assert torch.allclose(ctx[0], torch.eye(4, dtype=torch.float64), atol=1e-12)
    dists = camera_centres(ctx).norm(dim=-1)
    assert dists.max().item() == pytest.approx(1 / CAMERA_SCALE_MULTIPLIER, rel=1e-9)
    raw = camera_centres(w2c[:3])
    assert sim.scale == pytest.approx(CAMERA_SCALE_MULTIPLIER * (raw - raw[0]).norm(dim=-1).max().item())
    assert tgt.shape == (2, 4, 4)
    # targets are transformed, but do not set the scale
    assert torch.allclose(tgt, sim.w2c_to_normalized(w2c[3:]))


@given(R=rotations(), t=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
       log_scale=st.floats(-4, 4), seed=st.integers(0, 2**16))
def test_normalized_cameras_invariant_to_world_similarity(R, t, log_scale, seed):
    w2c = _rig(4, seed)
    moved = _move_world(w2c, R, np.asarray(t, dtype=np.float64), 10.0 ** log_scale)
    a_ctx, a_tgt, _ = normalize_poses(w2c[:3], w2c[3:])
    b_ctx, b_tgt, _ = normalize_poses(moved[:3], moved[3:])
    assert torch.allclose(a_ctx, b_ctx, atol=1e-6)
    assert torch.allclose(a_tgt, b_tgt, atol=1e-6)


@given(w2c=w2c_matrices(), seed=st.integers(0, 1000))
def test_similarity_round_trips_and_preserves_projection(w2c, seed):
    rig = torch.cat([w2c[None], _rig(2, seed)])
    ctx, _, sim = normalize_poses(rig)
    pts = torch.randn(30, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)) * 4
    assert torch.allclose(sim.points_to_world(sim.points_to_normalized(pts)), pts, atol=1e-9)
    assert torch.allclose(sim.w2c_to_world(ctx), rig, atol=1e-9)
    K = torch.tensor([[80.0, 0, 40], [0, 80, 30], [0, 0, 1]], dtype=torch.float64)
    px_world, z_world = project(pts, K, rig[1])
    px_norm, z_norm = project(sim.points_to_normalized(pts), K, ctx[1])
    assert torch.allclose(z_norm * sim.scale, z_world, atol=1e-8)
    front = z_world > 1e-3
    assert torch.allclose(px_norm[front], px_world[front], rtol=1e-6, atol=1e-5)
    M = sim.matrix()
    homog = torch.cat([pts, torch.ones(30, 1, dtype=torch.float64)], dim=1)
    assert torch.allclose((homog @ M.T)[:, :3], sim.points_to_normalized(pts), atol=1e-9)
    assert Similarity.from_dict(sim.to_dict()).scale == sim.scale


def test_coincident_context_cameras_raise_naming_the_views():
    w2c = _rig(3, 1)
    w2c[2] = w2c[1].clone()
    w2c[2, 0, 3] += 1e-7
    with pytest.raises(DegenerateCamerasError, match="'b'.*'c'|'c'.*'b'"):
        normalize_poses(w2c, names=["a", "b", "c"])
    same = torch.stack([w2c[0], w2c[0]])
    with pytest.raises(DegenerateCamerasError):
        normalize_poses(same)


def test_single_context_view_keeps_scale():
    w2c = _rig(2, 3)
    ctx, tgt, sim = normalize_poses(w2c[:1], w2c[1:])
    assert sim.scale == 1.0
    assert torch.allclose(ctx[0], torch.eye(4, dtype=torch.float64), atol=1e-12)


@given(log_ratio=st.floats(-3, 6), log_scale=st.floats(-4, 4), seed=st.integers(0, 2**16),
       spread=st.floats(1.0, 3.0))
def test_depth_guard_caps_the_normalized_near_at_any_world_scale(log_ratio, log_scale, seed, spread):
    """A rig whose nearest surface lies 10^log_ratio camera extents away: the guard rescales only when
    LagerNVS would put it beyond MAX_NORMALIZED_NEAR, and the result is still a similarity of the world."""
    w2c = _rig(3, seed)
    s = 10.0 ** log_scale
    w2c = _move_world(w2c, np.eye(3), np.zeros(3), s)
    raw = camera_centres(w2c)
    lager = CAMERA_SCALE_MULTIPLIER * (raw - raw[0]).norm(dim=-1).max().item()
    near = [lager * 10.0 ** log_ratio * f for f in (1.0, spread, spread ** 2)]
    ctx, _, sim = normalize_poses(w2c, context_near=near)
    plain_ctx, _, plain = normalize_poses(w2c)
    normalized_near = min(near) / sim.scale
    assert normalized_near <= MAX_NORMALIZED_NEAR * (1 + 1e-9)
    assert sim.scale >= plain.scale * (1 - 1e-12)
    if min(near) / plain.scale <= MAX_NORMALIZED_NEAR:
        assert sim.scale == plain.scale and torch.equal(ctx, plain_ctx)
    else:
        assert normalized_near == pytest.approx(MAX_NORMALIZED_NEAR, rel=1e-9)
    # rotations are those of LagerNVS; translations shrink by the extra factor, so projections agree
    assert torch.allclose(ctx[:, :3, :3], plain_ctx[:, :3, :3], atol=1e-12)
    assert torch.allclose(ctx[:, :3, 3] * sim.scale, plain_ctx[:, :3, 3] * plain.scale, rtol=1e-9, atol=1e-9 * s)
    # an unknown near (or the guard off) leaves LagerNVS exactly
    unknown, _, sim_unknown = normalize_poses(w2c, context_near=[near[0], None, near[2]])
    off, _, sim_off = normalize_poses(w2c, context_near=near, max_near=None)
    assert sim_unknown.scale == plain.scale and sim_off.scale == plain.scale
