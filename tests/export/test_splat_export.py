"""`pointweave export-splat`: the INRIA 3D Gaussian Splatting PLY and antimatter15 .splat layouts,
their values, a reference rasterizer's render beating fixed-size dots, and the CLI end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import plyfile
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.cli import main
from pipelines.render.config import FlythroughConfig
from pipelines.render.inputs import encode_input
from pipelines.render.report import new_stages
from pointweave.cameras import Cameras
from pointweave.model.points import PointSet, lift_points
from pointweave.normalize import Similarity
from pointweave.splat_export import (
    PLY_PROPERTIES,
    SH_C0,
    SPLAT_DTYPE,
    SplatExportError,
    SplatOptions,
    save_splats,
    splats_from_points,
)
from pointweave.splat_raster import psnr, render_dots, render_splats
from synth.scenes import ProceduralConfig, write_scene

H = W = 16
STRIDE = 4


def synthetic_points(confidence: torch.Tensor | None = None, seed: int = 0) -> PointSet:
    """Two 16x16 views looking down +z, a random depth per cell: a PointSet of 2·4·4 points."""
    g = torch.Generator().manual_seed(seed)
    V, h, w = 2, H // STRIDE, W // STRIDE
    K = torch.tensor([[20.0, 0, W / 2], [0, 22.0, H / 2], [0, 0, 1]]).expand(1, V, 3, 3).clone()
    w2c = torch.eye(4).expand(1, V, 4, 4).clone()
    w2c[0, 1, 0, 3] = -0.3
    cams = Cameras(K, w2c, H, W)
    depth = 1.0 + torch.rand(1, V, h, w, generator=g)
    pos, dirs, view = lift_points(depth, cams, STRIDE)
    M = pos.shape[1]
    conf = torch.rand(1, M, generator=g) if confidence is None else confidence.reshape(1, M)
    return PointSet(positions=pos, base=torch.zeros(1, M, 4), mats=torch.zeros(1, M, 4, 2), dirs=dirs,
                    colors=torch.rand(1, M, 3, generator=g), confidence=conf, source_view=view,
                    images=torch.rand(1, V, 3, H, W, generator=g), cameras=cams,
                    depths=torch.ones(1, V, H, W), near=torch.full((1, V), 0.5), far=torch.full((1, V), 3.0))


def read_ply(path) -> tuple[list[str], np.ndarray]:
    """A minimal binary PLY reader: the header lines and the vertex rows as a structured array."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    names = [line.split()[2] for line in header if line.startswith("property")]
    types = [line.split()[1] for line in header if line.startswith("property")]
    assert set(types) == {"float"}
    body = np.frombuffer(data[end:], dtype=np.dtype([(n, "<f4") for n in names]))
    return header, body


# ------------------------------------------------------------------------------------------ layout

def test_ply_has_exactly_the_inria_layout(tmp_path):
    points = synthetic_points()
    splats = splats_from_points(points)
    path = save_splats(splats, tmp_path / "s.ply")
    header, body = read_ply(path)
    assert header[:3] == ["ply", "format binary_little_endian 1.0", f"element vertex {len(splats)}"]
    assert header[-1] == "end_header"
    assert [line.split()[2] for line in header[3:-1]] == list(PLY_PROPERTIES)
    assert len(body) == len(splats) == points.num_points
    assert len(path.read_bytes()) == sum(len(line) + 1 for line in header) + 4 * 17 * len(splats)
    ply = plyfile.PlyData.read(str(path))  # an independent reader agrees
    assert [e.name for e in ply.elements] == ["vertex"]
    vertex = ply["vertex"]
    assert vertex.count == len(splats) and ply.byte_order == "<" and not ply.text
    assert [p.name for p in vertex.properties] == list(PLY_PROPERTIES)
    assert all(vertex.data.dtype[p.name] == np.dtype("<f4") for p in vertex.properties)
    assert np.all(vertex["nx"] == 0) and np.all(vertex["ny"] == 0) and np.all(vertex["nz"] == 0)


def test_values_round_trip(tmp_path):
    points = synthetic_points()
    splats = splats_from_points(points)
    _, body = read_ply(save_splats(splats, tmp_path / "s.ply"))
    rgb = 0.5 + SH_C0 * np.stack([body[f"f_dc_{i}"] for i in range(3)], -1)
    np.testing.assert_allclose(rgb, points.colors[0].numpy(), atol=1e-5)
    lo, hi = SplatOptions().opacity_range
    np.testing.assert_allclose(1 / (1 + np.exp(-body["opacity"])), lo + (hi - lo) * points.confidence[0].numpy(),
                               atol=1e-5)
    scales = np.exp(np.stack([body[f"scale_{i}"] for i in range(3)], -1))
    np.testing.assert_allclose(scales, splats.scales, rtol=1e-5)
    np.testing.assert_allclose(scales[:, 2], 0.1 * scales[:, 0], rtol=1e-5)  # a thin disc
    q = np.stack([body[f"rot_{i}"] for i in range(4)], -1).astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    # the thin axis is the source ray: Σ n = (thin scale)² n
    n = points.dirs[0].double().numpy()
    cov = splats.covariances()
    np.testing.assert_allclose(np.einsum("nij,nj->ni", cov, n), scales[:, 2:3] ** 2 * n, rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(np.stack([body["x"], body["y"], body["z"]], -1), points.positions[0].numpy(),
                               atol=1e-6)


def test_splat_file_records_decode(tmp_path):
    points = synthetic_points()
    splats = splats_from_points(points)
    path = save_splats(splats, tmp_path / "s.splat")
    data = path.read_bytes()
    assert len(data) == 32 * len(splats) and SPLAT_DTYPE.itemsize == 32
    rec = np.frombuffer(data, SPLAT_DTYPE)
    order = np.lexsort((np.arange(len(splats)), -np.prod(splats.scales.astype(np.float64), -1) * splats.opacities))
    np.testing.assert_array_equal(rec["position"], splats.positions[order])
    np.testing.assert_allclose(rec["scale"], splats.scales[order])
    np.testing.assert_allclose(rec["rgba"][:, :3] / 255.0, splats.colors[order], atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(rec["rgba"][:, 3] / 255.0, splats.opacities[order], atol=0.5 / 255 + 1e-6)
    q = (rec["rot"].astype(np.float64) - 128.0) / 128.0
    np.testing.assert_allclose(q, splats.rotations[order], atol=1 / 128 + 1e-6)


def test_non_finite_and_empty_are_refused(tmp_path):
    points = synthetic_points()
    points.positions[0, 3] = float("nan")
    points.confidence[0, 5] = float("inf")
    splats = splats_from_points(points)
    assert len(splats) == points.num_points - 2 and splats.dropped == 2
    assert np.isfinite(splats.positions).all() and np.isfinite(splats.opacities).all()
    none = splats_from_points(points.take(torch.tensor([[3]])))  # only the NaN point
    assert len(none) == 0 and none.dropped == 1
    with pytest.raises(SplatExportError, match=r"e\.ply: no Gaussians"):
        save_splats(none, tmp_path / "e.ply")
    assert not (tmp_path / "e.ply").exists()
    with pytest.raises(SplatExportError, match=r"s\.obj.*\.ply.*\.splat"):
        save_splats(splats, tmp_path / "s.obj")


@settings(max_examples=25, deadline=None)
@given(scale=st.sampled_from([1e-6, 1e-3, 1.0, 1e3, 1e6]), conf=st.sampled_from([0.0, 1.0]))
def test_world_scale_is_exact_and_extreme_confidence_is_finite(scale, conf):
    points = synthetic_points(confidence=torch.full((2 * 16,), conf))
    unit = splats_from_points(points, Similarity.identity())
    sim = Similarity(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), scale)
    scaled = splats_from_points(points, sim)
    np.testing.assert_allclose(scaled.positions, unit.positions * scale, rtol=1e-6)
    np.testing.assert_allclose(scaled.scales, unit.scales * scale, rtol=1e-6)
    np.testing.assert_allclose(scaled.rotations, unit.rotations, atol=1e-7)
    from pointweave.splat_export import ply_body

    body = ply_body(scaled)
    assert np.isfinite(body).all() and len(scaled) == points.num_points


# --------------------------------------------------------------------------- scene: render, CLI

@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    cfg = ProceduralConfig(size=(48, 48), regime_weights={"orbit": 1.0}, supersample=1)
    write_scene(7, root / "scene", cfg, num_views=5)
    return root / "scene"


def test_reference_render_beats_fixed_dots(scene_dir, tmp_path):
    enc = encode_input(scene_dir, FlythroughConfig(context=2, progress=False), tmp_path / "s", new_stages())
    splats = splats_from_points(enc.points, enc.similarity)
    pts = enc.points
    K = pts.cameras.K[0].double().numpy()
    w2c = enc.similarity.w2c_to_world(pts.cameras.w2c[0].double()).numpy()
    Hc, Wc = pts.cameras.height, pts.cameras.width
    for v in range(pts.num_views):
        photo = pts.images[0, v].permute(1, 2, 0).double().numpy()
        ours = psnr(render_splats(splats, K[v], w2c[v], Hc, Wc), photo)
        dots = psnr(render_dots(splats, K[v], w2c[v], Hc, Wc, size=2), photo)
        assert math.isfinite(ours) and ours > dots + 1.0, (v, ours, dots)


def test_cli_end_to_end(scene_dir, tmp_path, capsys):
    out = tmp_path / "g.ply"
    assert main(["export-splat", str(scene_dir), "-o", str(out), "--untrained", "--context", "2", "--quiet",
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    _, body = read_ply(out)
    assert summary["splats"] == len(body) > 0 and summary["dropped"] >= 0 and summary["path"] == str(out)
    splat = tmp_path / "g.splat"
    assert main(["export-splat", str(scene_dir), "-o", str(splat), "--untrained", "--context", "2", "--quiet"]) == 0
    assert splat.stat().st_size == 32 * len(body)
    capsys.readouterr()
    bad = tmp_path / "g.obj"
    assert main(["export-splat", str(scene_dir), "-o", str(bad), "--untrained", "--quiet"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "g.obj" in err[0] and ".splat" in err[0]
    assert not bad.exists() and sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["g.ply", "g.splat"]
