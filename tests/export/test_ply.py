"""PointSet ⇄ PLY: exact round trip of every attribute, render from PLY == render from memory,
standard readers see a coloured point cloud, and broken file sets are refused in one line."""

from __future__ import annotations

import json
from dataclasses import fields

import numpy as np
import open3d as o3d
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pointweave.cameras import Cameras
from pointweave.errors import OutputExistsError, PointWeaveError
from pointweave.model import PointSet, PointWeave
from pointweave.normalize import Similarity
from pointweave.ply import PlyError, load_ply, save_ply, sidecar_paths
from pointweave.presets import get_preset
from pointweave.views import Views

H = W = 32


def similarity(seed: int = 1, scale: float = 2.5) -> Similarity:
    R = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    return Similarity(R, torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64), scale)


@pytest.fixture(scope="module")
def model() -> PointWeave:
    torch.manual_seed(0)
    return PointWeave(get_preset("cpu")).eval()


@pytest.fixture(scope="module")
def encoded(model) -> PointSet:
    gen = torch.Generator().manual_seed(1)
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]).expand(1, 2, 3, 3).clone()
    w2c = torch.eye(4).expand(1, 2, 4, 4).clone()
    w2c[0, 1, 0, 3] = -0.4
    images = torch.rand(1, 2, 3, H, W, generator=gen)
    ctx = Views(images, Cameras(K, w2c, H, W), torch.full((1, 2), 0.5), torch.full((1, 2), 5.0))
    with torch.inference_mode():
        return model.encode(ctx)


def target_cameras() -> Cameras:
    K = torch.tensor([[28.0, 0, 16], [0, 28.0, 16], [0, 0, 1]]).view(1, 1, 3, 3)
    w2c = torch.eye(4).view(1, 1, 4, 4).clone()
    w2c[0, 0, 0, 3] = -0.2
    return Cameras(K, w2c, H, W)


def assert_same(a: PointSet, b: PointSet) -> None:
    for f in fields(PointSet):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, Cameras):
            assert torch.equal(x.K, y.K) and torch.equal(x.w2c, y.w2c), f.name
            assert (x.height, x.width) == (y.height, y.width)
        elif x is None:
            assert y is None, f.name
        else:
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert torch.equal(x, y), f"{f.name} differs after the round trip"


@pytest.mark.parametrize("frame", ["world", "normalized"])
def test_round_trip_is_exact_for_every_attribute(encoded, tmp_path, frame):
    sim = similarity()
    ply, sidecar, companion = save_ply(encoded, tmp_path / "points.ply", sim, preset="cpu", frame=frame,
                                       source_images=["a.png", "b.png"], context_indices=[3, 7])
    back, info = load_ply(ply)
    assert_same(encoded.detach(), back)
    assert info.preset == "cpu" and (info.point_dim, info.rank) == (32, 8) and info.frame == frame
    assert info.source_images == ["a.png", "b.png"] and info.context_indices == [3, 7]
    assert torch.equal(info.similarity.R, sim.R) and info.similarity.scale == sim.scale
    meta = json.loads(sidecar.read_text())
    assert meta["num_points"] == encoded.num_points and meta["companion"]["file"] == companion.name


def test_viewer_facing_fields_are_in_the_input_world(encoded, tmp_path):
    sim = similarity()
    ply, _, _ = save_ply(encoded, tmp_path / "points.ply", sim, preset="cpu")
    legacy = o3d.io.read_point_cloud(str(ply))  # what MeshLab/CloudCompare-style readers see
    assert legacy.has_colors() and legacy.has_normals()
    assert len(legacy.points) == encoded.num_points
    world = sim.points_to_world(encoded.positions[0].double()).numpy()
    np.testing.assert_allclose(np.asarray(legacy.points), world, rtol=0, atol=1e-9)
    normals = sim.directions_to_world(encoded.dirs[0].double()).numpy()
    np.testing.assert_allclose(np.asarray(legacy.normals), normals, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(legacy.normals), axis=1), 1.0, atol=1e-5)
    rgb8 = np.round(encoded.colors[0].clamp(0, 1).numpy() * 255)
    np.testing.assert_allclose(np.asarray(legacy.colors) * 255, rgb8, atol=1e-6)
    header = ply.read_bytes().split(b"end_header")[0].decode()
    assert "property double x" in header and "property uchar red" in header
    assert "b_31" in header and "A_255" in header and "A_256" not in header
    assert "confidence" in header and "source_view" in header
    for splat in ("f_dc_", "scale_", "rot_", "f_rest_", "opacity"):
        assert splat not in header


def test_render_from_ply_equals_render_from_memory(model, encoded, tmp_path):
    ply, _, _ = save_ply(encoded, tmp_path / "points.ply", similarity(), preset="cpu")
    back, _ = load_ply(ply)
    cams = target_cameras()
    with torch.inference_mode():
        ref = model.render(encoded, cams).image
        got = model.render(back, cams).image
    assert ref.shape == (1, 1, 3, H, W)
    assert float((ref - got).abs().max()) <= 1e-5
    assert float(ref.std()) > 0  # a non-trivial image was compared


point_counts = st.integers(1, 12)


@given(M=point_counts, C=st.integers(1, 5), R=st.integers(1, 3), V=st.integers(1, 3), seed=st.integers(0, 2**16),
       tiny=st.booleans(), frame=st.sampled_from(["world", "normalized"]))
def test_round_trip_property(tmp_path_factory, M, C, R, V, seed, tiny, frame):
    gen = torch.Generator().manual_seed(seed)
    hh, ww = 4, 8
    positions = torch.randn(1, M, 3, generator=gen) * (1e-30 if tiny else 10.0)
    positions[0, 0] = torch.tensor([0.0, -0.0, 1e-38])  # zeros and subnormal-adjacent values survive too
    dirs = torch.nn.functional.normalize(torch.randn(1, M, 3, generator=gen), dim=-1)
    points = PointSet(
        positions=positions, base=torch.randn(1, M, C, generator=gen), mats=torch.randn(1, M, C, R, generator=gen),
        dirs=dirs, colors=torch.rand(1, M, 3, generator=gen), confidence=torch.rand(1, M, generator=gen),
        source_view=torch.randint(0, V, (1, M), generator=gen), images=torch.rand(1, V, 3, hh, ww, generator=gen),
        cameras=Cameras(torch.rand(1, V, 3, 3, generator=gen), torch.rand(1, V, 4, 4, generator=gen), hh, ww),
        depths=torch.rand(1, V, hh, ww, generator=gen), near=torch.rand(1, V, generator=gen),
        far=torch.rand(1, V, generator=gen) + 1, coarse_depths=None)
    folder = tmp_path_factory.mktemp("prop")
    ply, _, _ = save_ply(points, folder / "p.ply", similarity(seed % 7, 0.01 + seed % 5), preset="x", frame=frame)
    back, info = load_ply(ply)
    assert_same(points, back)
    assert (info.point_dim, info.rank) == (C, R)


def test_existing_outputs_are_refused_without_overwrite(encoded, tmp_path):
    save_ply(encoded, tmp_path / "points.ply", preset="cpu")
    with pytest.raises(OutputExistsError, match="--overwrite"):
        save_ply(encoded, tmp_path / "points.ply", preset="cpu")
    save_ply(encoded, tmp_path / "points.ply", preset="cpu", overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["points.ply", "points.pointweave.json",
                                                          "points.pointweave.npz"]


def test_batch_of_two_is_refused(encoded, tmp_path):
    two = PointSet(**{f.name: (torch.cat([getattr(encoded, f.name)] * 2) if isinstance(getattr(encoded, f.name),
                                                                                      torch.Tensor) else
                               getattr(encoded, f.name)) for f in fields(PointSet)})
    with pytest.raises(PlyError, match="batch 2"):
        save_ply(two, tmp_path / "p.ply", preset="cpu")


@pytest.fixture
def saved(encoded, tmp_path):
    return save_ply(encoded, tmp_path / "points.ply", similarity(), preset="cpu")


def one_line(err: pytest.ExceptionInfo) -> str:
    text = str(err.value)
    assert "\n" not in text and isinstance(err.value, PointWeaveError)
    return text


def test_missing_sidecar_or_companion(saved):
    ply, sidecar, companion = saved
    companion.unlink()
    with pytest.raises(PlyError) as err:
        load_ply(ply)
    assert "npz" in one_line(err)
    sidecar.unlink()
    with pytest.raises(PlyError) as err:
        load_ply(ply)
    assert "sidecar" in one_line(err) and "export-ply" in one_line(err)


def test_sidecar_from_another_export_is_refused(encoded, saved, tmp_path):
    ply, sidecar, _ = saved
    other = save_ply(encoded, tmp_path / "other" / "points.ply", similarity(seed=5), preset="cpu")
    sidecar.write_text(other[1].read_text())
    with pytest.raises(PlyError) as err:
        load_ply(ply)
    assert "does not match its sidecar" in one_line(err)
    # even with the checksum check off, the transform no longer maps the model-frame copy onto x y z
    with pytest.raises(PlyError) as err:
        load_ply(ply, verify_checksum=False)
    assert "transform" in one_line(err)


def _rewrite_without(ply, sidecar, name: str) -> None:
    cloud = o3d.t.io.read_point_cloud(str(ply))
    del cloud.point[name]
    o3d.t.io.write_point_cloud(str(ply), cloud)
    meta = json.loads(sidecar.read_text())
    import hashlib

    meta["ply"]["sha256"] = hashlib.sha256(ply.read_bytes()).hexdigest()
    sidecar.write_text(json.dumps(meta))


@pytest.mark.parametrize("name", ["A_17", "b_0", "confidence", "source_view", "model_x", "normals"])
def test_ply_missing_a_required_field(saved, name):
    ply, sidecar, _ = saved
    _rewrite_without(ply, sidecar, name)
    with pytest.raises(PlyError) as err:
        load_ply(ply)
    assert name in one_line(err) and "missing" in one_line(err)


def test_companion_with_pickled_objects_is_refused(saved):
    ply, sidecar, companion = saved
    np.savez(companion, images=np.array([object()], dtype=object))
    meta = json.loads(sidecar.read_text())
    import hashlib

    meta["companion"]["sha256"] = hashlib.sha256(companion.read_bytes()).hexdigest()
    sidecar.write_text(json.dumps(meta))
    with pytest.raises(PlyError) as err:
        load_ply(ply)
    assert companion.name in one_line(err)


def test_edited_ply_is_refused(saved):
    ply, _, _ = saved
    data = bytearray(ply.read_bytes())
    data[-5] ^= 0xFF
    ply.write_bytes(bytes(data))
    with pytest.raises(PlyError, match="SHA-256"):
        load_ply(ply)


def test_sidecar_names(tmp_path):
    assert [p.name for p in sidecar_paths(tmp_path / "demo_points.ply")] == [
        "demo_points.pointweave.json", "demo_points.pointweave.npz"]
