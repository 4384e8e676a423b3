"""`pointweave export-dataset` (issue #31): a Scene as a nerfstudio transforms.json or a COLMAP text model
that pycolmap and our own importers read back to the same cameras; atomic, refusing, one-line errors;
and the OpenCV w2c <-> OpenGL c2w conversion round trip at extreme poses and scales."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from geometry_strategies import rotations
from hypothesis import given, settings
from hypothesis import strategies as st

from ingest import ingest_any
from ingest.convert import w2c_from_c2w_opengl
from ingest.export_dataset import c2w_opengl_from_w2c, w2c_from_c2w_opengl_exact
from ingest.formats import ImportOptions
from pipelines.cli import main
from pointweave.images import save_image
from pointweave.scene import Scene
from pointweave.scene_points import write_points_npz
from synth.scenes import ProceduralConfig, write_scene

NO_POINTS = ImportOptions(triangulate=False)  # read-back checks cameras only: skip the triangulation


def _look_at(centre: np.ndarray) -> np.ndarray:
    """OpenCV w2c of a camera at ``centre`` looking at the origin (world z up)."""
    z = -centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, -R @ centre
    return w2c


@pytest.fixture(scope="module")
def procedural(tmp_path_factory) -> Path:
    """A procedural Scene (40x48, non-square) with a few sparse points written beside it."""
    root = tmp_path_factory.mktemp("procedural")
    cfg = ProceduralConfig(size=(48, 40), regime_weights={"orbit": 1.0}, supersample=1)
    write_scene(7, root / "scene", cfg, num_views=4)
    xyz = np.random.default_rng(0).normal(size=(25, 3))
    write_points_npz(root / "scene" / "sparse_points.npz", xyz, [np.arange(25)] * 4)
    return root / "scene"


@pytest.fixture(scope="module")
def from_transforms(tmp_path_factory) -> Path:
    """A Scene imported from a tiny transforms.json with per-frame intrinsics and two image sizes."""
    root = tmp_path_factory.mktemp("transforms")
    data = root / "data"
    (data / "images").mkdir(parents=True)
    rng = np.random.default_rng(1)
    frames = []
    for k in range(3):
        w, h = (36, 30) if k == 2 else (40, 30)
        save_image(data / "images" / f"f{k}.png", rng.random((h, w, 3)).astype(np.float32))
        angle = 0.7 * k
        w2c = _look_at(np.array([3.0 * np.cos(angle), 3.0 * np.sin(angle), 1.0 + 0.2 * k]))
        frames.append({"file_path": f"images/f{k}.png", "transform_matrix": c2w_opengl_from_w2c(w2c).tolist(),
                       "fl_x": 31.0 + k, "fl_y": 33.5 + k, "cx": w / 2 + 0.25 * k, "cy": h / 2 - 0.5, "w": w, "h": h})
    (data / "transforms.json").write_text(json.dumps({"camera_model": "PINHOLE", "frames": frames}))
    ingest_any(data, root / "scene", fmt="transforms_json", options=NO_POINTS)
    return root / "scene"


def _export(scene: Path, out: Path, fmt: str, *extra: str) -> int:
    return main(["export-dataset", str(scene), "-o", str(out), "--format", fmt, "--quiet", *extra])


def _by_stem(scene: Scene) -> dict[str, object]:
    return {Path(v.image).stem: v for v in scene.views}


def _assert_same_cameras(source: Scene, back: Scene) -> None:
    a, b = _by_stem(source), _by_stem(back)
    assert sorted(a) == sorted(b)
    for stem, view in a.items():
        other = b[stem]
        assert (other.width, other.height) == (view.width, view.height), stem
        np.testing.assert_allclose(other.K, view.K, atol=1e-6, rtol=0, err_msg=stem)
        np.testing.assert_allclose(other.w2c, view.w2c, atol=1e-6, rtol=0, err_msg=stem)


def _listing(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


@pytest.mark.parametrize("fixture", ["procedural", "from_transforms"])
@pytest.mark.parametrize("fmt, importer", [("colmap", "colmap"), ("nerfstudio", "transforms_json")])
def test_exports_read_back_to_the_same_cameras(request, tmp_path, fixture, fmt, importer):
    scene_dir = request.getfixturevalue(fixture)
    source = Scene.load(scene_dir)
    assert _export(scene_dir, tmp_path / "out", fmt) == 0
    back, _ = ingest_any(tmp_path / "out", tmp_path / "back", fmt=importer, options=NO_POINTS)
    _assert_same_cameras(source, back)
    files = _listing(tmp_path / "out")
    images = [f"images/{Path(v.image).name}" for v in source.views]
    assert set(images) <= set(files)
    if fmt == "colmap":
        assert {"sparse/0/cameras.txt", "sparse/0/images.txt", "sparse/0/points3D.txt"} <= set(files)
    else:
        assert "transforms.json" in files
        assert ("sparse_pc.ply" in files) == (fixture == "procedural")  # the imported one has no points


def test_colmap_export_reads_with_pycolmap(procedural, from_transforms, tmp_path):
    for scene_dir, cameras, points in [(procedural, 1, 25), (from_transforms, 3, 0)]:
        out = tmp_path / scene_dir.parent.name
        assert _export(scene_dir, out, "colmap") == 0
        rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
        scene = Scene.load(scene_dir)
        assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (cameras, len(scene), points)
        for image in rec.images.values():
            view = _by_stem(scene)[Path(image.name).stem]
            w2c = np.eye(4)
            w2c[:3] = image.cam_from_world().matrix()
            np.testing.assert_allclose(w2c, view.w2c, atol=1e-6)
            camera = rec.cameras[image.camera_id]
            assert (camera.model_name, camera.width, camera.height) == ("PINHOLE", view.width, view.height)
            np.testing.assert_allclose(camera.calibration_matrix(), view.K, atol=1e-6)


def test_nerfstudio_layout(procedural, from_transforms, tmp_path):
    assert _export(procedural, tmp_path / "ns", "nerfstudio") == 0
    meta = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    scene = Scene.load(procedural)
    assert meta["camera_model"] == "PINHOLE" and meta["ply_file_path"] == "sparse_pc.ply"
    assert meta["applied_transform"] == np.eye(4)[:3].tolist()
    assert (meta["w"], meta["h"], meta["fl_x"]) == (40, 48, scene.views[0].K[0, 0])  # shared: top level
    assert [f["file_path"] for f in meta["frames"]] == [f"images/{Path(v.image).name}" for v in scene.views]
    c2w = np.array(meta["frames"][0]["transform_matrix"])
    np.testing.assert_allclose(c2w[:3, 3], scene.centers()[0], atol=1e-9)
    np.testing.assert_allclose(-c2w[:3, 2], scene.views[0].w2c[2, :3], atol=1e-9)  # OpenGL looks along -z
    ply = (tmp_path / "ns" / "sparse_pc.ply").read_bytes()
    header, body = ply.split(b"end_header\n", 1)
    assert b"element vertex 25" in header and b"property uchar red" in header and len(body) == 25 * 27
    assert np.frombuffer(body, np.dtype([("xyz", "<f8", 3), ("rgb", "u1", 3)]))["rgb"].tolist() == [[128] * 3] * 25
    # views of different sizes: intrinsics per frame
    assert _export(from_transforms, tmp_path / "ns2", "nerfstudio") == 0
    meta = json.loads((tmp_path / "ns2" / "transforms.json").read_text())
    assert "fl_x" not in meta and all({"fl_x", "fl_y", "cx", "cy", "w", "h"} <= set(f) for f in meta["frames"])
    assert "ply_file_path" not in meta


def test_json_line(procedural, tmp_path, capsys):
    capsys.readouterr()
    assert main(["export-dataset", str(procedural), "-o", str(tmp_path / "c"), "--format", "colmap", "--json"]) == 0
    line = capsys.readouterr().out.strip()
    assert len(line.splitlines()) == 1
    assert json.loads(line) == {"format": "colmap", "frames": 4, "points": 25, "path": str(tmp_path / "c")}


def test_existing_output_is_refused(procedural, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    capsys.readouterr()
    assert _export(procedural, out, "nerfstudio") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(out) in err and "--overwrite" in err
    assert _listing(out) == ["keep.txt"]
    assert _export(procedural, out, "nerfstudio", "--overwrite") == 0
    assert "keep.txt" not in _listing(out) and (out / "transforms.json").is_file()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary folder left


@pytest.mark.parametrize("make", ["empty", "text_file", "missing"])
def test_bad_input_is_one_line_and_leaves_nothing(tmp_path, capsys, make):
    bad = tmp_path / "notascene"
    if make != "missing":
        bad.mkdir()
    if make == "text_file":
        (bad / "notes.txt").write_text("hello")
    out = tmp_path / "out" / "ds"
    capsys.readouterr()
    assert _export(bad, out, "colmap") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "error" in err, err
    assert "--format" not in err  # ingest's own fix would mislead here
    assert not out.exists()


def test_broken_scene_json_is_one_line(tmp_path, capsys):
    bad = tmp_path / "broken"
    bad.mkdir()
    (bad / "scene.json").write_text("{not json")
    capsys.readouterr()
    assert _export(bad, tmp_path / "ds", "nerfstudio") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "scene.json" in err
    assert not (tmp_path / "ds").exists()


@settings(max_examples=300, deadline=None)
@given(R=rotations(), log_scale=st.floats(-6, 6), direction=st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_opencv_w2c_opengl_c2w_round_trip(R, log_scale, direction):
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = np.asarray(direction) * 10.0 ** log_scale
    c2w = c2w_opengl_from_w2c(w2c)
    scale = max(1.0, np.abs(w2c[:3, 3]).max())
    # the camera centre, the OpenGL axes (y up = -y down, looking along -z = +z forward), a rigid matrix
    np.testing.assert_allclose(c2w[:3, 3], -R.T @ w2c[:3, 3], atol=1e-12 * scale)
    np.testing.assert_allclose(c2w[:3, :3], R.T @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(c2w[3], [0, 0, 0, 1])
    assert np.linalg.det(c2w[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(w2c_from_c2w_opengl_exact(c2w), w2c, atol=1e-12 * scale)
    # what our transforms.json importer does with it gives the pose back
    np.testing.assert_allclose(w2c_from_c2w_opengl(c2w), w2c, atol=1e-9 * scale)
