"""Importers: every converted camera set must pass a geometric check that a wrong convention fails."""

from __future__ import annotations

import io
import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import shared_set
from PIL import Image
from scipy.spatial.transform import Rotation

from ingest import ingest_any
from ingest.convert import w2c_from_c2w_opengl
from ingest.detect import detect_format
from ingest.errors import IngestError
from ingest.formats import ImportOptions
from ingest.formats.colmap_model import import_colmap
from ingest.formats.dtu import import_dtu
from ingest.formats.llff import import_llff
from ingest.formats.middlebury import import_middlebury, read_bounding_box, read_par
from ingest.formats.re10k import import_re10k
from ingest.formats.transforms_json import import_transforms_json
from ingest.report import REPORT_FILE
from pointweave.errors import OutputExistsError
from pointweave.scene import Scene
from pointweave.scene_points import load_view_points

QUIET = ImportOptions(progress=False)


def _textured(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.random((max(2, h // 8), max(2, w // 8), 3))
    return (cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)


def _axes_meet(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares point nearest to every optical axis, and each axis' angle (deg) to it."""
    w2c = scene.w2c_array()
    centers, axes = scene.centers(), w2c[:, 2, :3]
    A = sum(np.eye(3) - np.outer(d, d) for d in axes)
    b = sum((np.eye(3) - np.outer(d, d)) @ c for c, d in zip(centers, axes, strict=True))
    point = np.linalg.solve(A, b)
    to_point = point - centers
    to_point /= np.linalg.norm(to_point, axis=1, keepdims=True)
    return point, np.degrees(np.arccos(np.clip((to_point * axes).sum(1), -1, 1)))


# ------------------------------------------------------------------------------------- Middlebury
@pytest.mark.shared_data
def test_middlebury_bounding_box_centre_projects_into_every_view(tmp_path):
    src = shared_set("middlebury_templeSparseRing")
    scene, report = import_middlebury(src, tmp_path / "scene", QUIET)
    assert len(scene) == 16 and report.images_registered == 16
    box = read_bounding_box(src)
    assert box is not None
    centre = box.mean(axis=0)
    for view in scene.views:
        cam = view.w2c[:3, :3] @ centre + view.w2c[:3, 3]
        assert cam[2] > 0, view.name
        u, v, _ = view.K @ cam / cam[2]
        assert 0 <= u < view.width and 0 <= v < view.height, (view.name, u, v)
        assert view.near < cam[2] < view.far
    par = {name: K for name, K, _ in read_par(next(src.glob("*_par.txt")))}
    np.testing.assert_array_equal(scene.views[0].K, par[scene.views[0].name])
    assert (tmp_path / "scene" / REPORT_FILE).is_file()
    assert scene.provenance["importer"] == "middlebury"


def test_middlebury_bad_line_names_the_file(tmp_path):
    (tmp_path / "x_par.txt").write_text("1\nimg.png 1 2 3\n")
    with pytest.raises(IngestError, match=r"x_par\.txt: camera line 1 has 4 fields"):
        import_middlebury(tmp_path, tmp_path / "out", QUIET)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------- transforms.json
@pytest.mark.shared_data
def test_fox_cameras_look_at_a_common_point_and_are_undistorted(tmp_path):
    src = shared_set("fox")
    meta = json.loads((src / "transforms.json").read_text())
    w2c = np.stack([w2c_from_c2w_opengl(f["transform_matrix"]) for f in meta["frames"]])
    centers = -np.einsum("nji,nj->ni", w2c[:, :3, :3], w2c[:, :3, 3])
    fake = Scene(tmp_path, [], {})
    fake.w2c_array = lambda: w2c  # the geometric check on all 67 converted cameras, no images needed
    fake.centers = lambda: centers
    point, angles = _axes_meet(fake)
    assert np.median(angles) < 10 and angles.max() < 25, angles
    depths = np.einsum("nj,nj->n", w2c[:, 2, :3], np.broadcast_to(point, centers.shape)) + w2c[:, 2, 3]
    assert np.all(depths > 0)  # the common point is in front of every camera (fails without the axis flip)

    # Import four frames (copied: paths in a dataset file may not leave its folder) and check the
    # OPENCV distortion was removed.
    subset = dict(meta, frames=meta["frames"][:4])
    (tmp_path / "t").mkdir()
    for f in subset["frames"]:
        (tmp_path / "t" / f["file_path"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / f["file_path"], tmp_path / "t" / f["file_path"])
    (tmp_path / "t" / "transforms.json").write_text(json.dumps(subset))
    scene, report = import_transforms_json(tmp_path / "t", tmp_path / "scene",
                                           ImportOptions(working_size=480, progress=False))
    assert len(scene) == 4 and report.details["undistorted_views"] == 4
    view = scene.views[0]
    assert max(view.width, view.height) == 480 and view.height > view.width  # portrait kept
    np.testing.assert_allclose(view.w2c, w2c[0], atol=1e-9)
    # The written pixels must be OpenCV's undistortion of the raw photo into the Scene's pinhole K.
    # (OpenCV puts pixel centres at integers, PointWeave and COLMAP at +0.5: shift both K.)
    half = np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    K_raw = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1]])
    dist = np.array([meta["k1"], meta["k2"], meta["p1"], meta["p2"]])
    full_w, full_h = 1067, 1897  # COLMAP's valid-pixel crop of the 1080x1920 photo
    K_full = view.K.copy()
    K_full[0] *= full_w / view.width
    K_full[1] *= full_h / view.height
    maps = cv2.initUndistortRectifyMap(K_raw - half, dist, None, K_full - half, (full_w, full_h), cv2.CV_32FC1)
    raw = np.asarray(Image.open(src / meta["frames"][0]["file_path"]).convert("RGB"), dtype=np.float32) / 255
    reference = cv2.resize(cv2.remap(raw, *maps, cv2.INTER_LINEAR), (view.width, view.height),
                           interpolation=cv2.INTER_AREA)
    written = scene.load_image(0)
    naive = cv2.resize(raw, (view.width, view.height), interpolation=cv2.INTER_AREA)
    band = np.zeros(written.shape[:2], bool)  # the outer band, where the distortion moves pixels most
    band[10:-10, 10:-10] = True
    band[view.height // 5:-view.height // 5, view.width // 5:-view.width // 5] = False
    gray = cv2.cvtColor(reference, cv2.COLOR_RGB2GRAY)
    edges = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
    band &= edges > np.percentile(edges[band], 80)  # textured pixels: misalignment shows there
    err = np.abs(written - reference)[band].mean()
    err_naive = np.abs(naive - reference)[band].mean()
    assert err < 0.02 and err < 0.5 * err_naive, (err, err_naive)  # measured 0.009 vs 0.034


def test_transforms_json_blender_style_camera_angle(tmp_path):
    Image.fromarray(_textured(40, 60, 0)).save(tmp_path / "r_0.png")
    c2w = np.eye(4)
    c2w[:3, 3] = [0, 0, 4]  # OpenGL camera at z=4 looking down -z towards the origin
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": 2 * np.arctan(30 / 50),
         "frames": [{"file_path": "./r_0", "transform_matrix": c2w.tolist()}]}))
    scene, _ = import_transforms_json(tmp_path, tmp_path / "out", QUIET)
    view = scene.views[0]
    np.testing.assert_allclose(view.K, [[50, 0, 30], [0, 50, 20], [0, 0, 1]], atol=1e-9)
    origin_cam = view.w2c[:3, 3]
    np.testing.assert_allclose(origin_cam, [0, 0, 4], atol=1e-12)  # origin 4 units in front


# ------------------------------------------------------------------------------------- LLFF
def _read_points3d_bin(path: Path) -> np.ndarray:
    data = path.read_bytes()
    (n,), offset, xyz = struct.unpack_from("<Q", data, 0), 8, []
    for _ in range(n):
        _, x, y, z = struct.unpack_from("<Qddd", data, offset)
        offset += 8 + 24 + 3 + 8
        (track,) = struct.unpack_from("<Q", data, offset)
        offset += 8 + 8 * track
        xyz.append((x, y, z))
    return np.array(xyz)


@pytest.mark.shared_data
def test_fern_is_forward_facing_with_points_inside_near_far(tmp_path):
    src = shared_set("llff_fern")
    scene, _ = import_llff(src, tmp_path / "scene", QUIET)
    assert len(scene) == 20
    w2c = scene.w2c_array()
    axes = w2c[:, 2, :3]
    mean_axis = axes.mean(0) / np.linalg.norm(axes.mean(0))
    assert np.degrees(np.arccos(axes @ mean_axis)).max() < 20  # all look the same way
    np.testing.assert_allclose(scene.views[0].K[0, 0], 3260.5 / 8, rtol=0.01)
    points = _read_points3d_bin(src / "sparse" / "0" / "points3D.bin")
    for view in scene.views:
        z = points @ view.w2c[2, :3] + view.w2c[2, 3]
        assert np.mean(z > 0) > 0.99
        assert np.mean((z > view.near * 0.9) & (z < view.far * 1.1)) > 0.95, view.name
    # LLFF brings its bounds but no points: they are triangulated with the known poses (issue #17)
    observed = load_view_points(tmp_path / "scene")
    assert set(observed) == {v.name for v in scene.views}
    for view in scene.views:
        seen = observed[view.name]
        assert len(seen) > 50, view.name
        z = seen @ view.w2c[2, :3] + view.w2c[2, 3]
        assert np.median(z) > view.near and np.median(z) < view.far


@pytest.mark.shared_data
def test_fern_sparse_without_images_bin_gives_a_clear_error(tmp_path):
    with pytest.raises(IngestError, match="no images.bin"):
        import_colmap(shared_set("llff_fern"), tmp_path / "x", QUIET)


def test_llff_wrong_shape_names_the_file(tmp_path):
    np.save(tmp_path / "poses_bounds.npy", np.zeros((3, 15)))
    with pytest.raises(IngestError, match=r"poses_bounds\.npy: expected an \(N, 17\) array"):
        import_llff(tmp_path, tmp_path / "out", QUIET)


# ------------------------------------------------------------------------------------- COLMAP
def _write_colmap_text(folder: Path, cams: list[np.ndarray], points: np.ndarray, K: np.ndarray, k1: float):
    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text(f"1 SIMPLE_RADIAL 96 64 {K[0, 0]} {K[0, 2]} {K[1, 2]} {k1}\n")
    lines, tracks = [], {i: [] for i in range(len(points))}
    for i, w2c in enumerate(cams, start=1):
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        t = w2c[:3, 3]
        lines.append(f"{i} {qw} {qx} {qy} {qz} {t[0]} {t[1]} {t[2]} 1 view{i}.png")
        obs = []
        for p, X in enumerate(points):
            x = w2c[:3, :3] @ X + t
            u, v = (K @ x / x[2])[:2]
            obs.append(f"{u} {v} {p + 1}")
            tracks[p].append(f"{i} {p}")
        lines.append(" ".join(obs))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("".join(
        f"{p + 1} {X[0]} {X[1]} {X[2]} 128 128 128 0.1 {' '.join(tracks[p])}\n" for p, X in enumerate(points)))


def test_colmap_text_model_keeps_poses_and_undistorts(tmp_path):
    K = np.array([[80.0, 0, 48], [0, 80.0, 32], [0, 0, 1]])
    cams = []
    for k, yaw in enumerate([-8.0, 0.0, 8.0]):
        R = Rotation.from_euler("y", yaw, degrees=True).as_matrix()
        cams.append(np.block([[R, np.array([[0.3 * k], [0.0], [4.0]])], [np.zeros((1, 3)), np.ones((1, 1))]]))
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-1, 1, 60), rng.uniform(-0.6, 0.6, 60), rng.uniform(-1, 1, 60)])
    _write_colmap_text(tmp_path / "ds" / "sparse" / "0", cams, points, K, k1=0.08)
    (tmp_path / "ds" / "images").mkdir()
    for i in range(1, 4):
        Image.fromarray(_textured(64, 96, i)).save(tmp_path / "ds" / "images" / f"view{i}.png")
    assert detect_format(tmp_path / "ds") == "colmap"
    scene, report = ingest_any(tmp_path / "ds", tmp_path / "scene", options=QUIET)
    assert [v.name for v in scene.views] == ["view1.png", "view2.png", "view3.png"]
    for view, w2c in zip(scene.views, cams, strict=True):
        np.testing.assert_allclose(view.w2c, w2c, atol=1e-9)
        depths = points @ w2c[2, :3] + w2c[2, 3]
        assert view.near <= depths.min() and view.far >= depths.max()
    assert report.details["undistorted_views"] == 3
    # the model's tracks stay beside the Scene as its sparse points (issue #17), keyed by view
    kept = load_view_points(tmp_path / "scene")
    assert sorted(kept) == ["view1.png", "view2.png", "view3.png"]
    for name in kept:
        np.testing.assert_allclose(np.sort(kept[name], axis=0), np.sort(points, axis=0), atol=1e-6)
    # The pinhole camera replaces SIMPLE_RADIAL: same focal scale, image cropped to valid pixels.
    assert scene.views[0].K[0, 0] != K[0, 0] or scene.views[0].width != 96
    assert Scene.load(tmp_path / "scene").views[0].width == scene.views[0].width


# ------------------------------------------------------------------------------------- DTU / IDR
def test_dtu_cameras_npz_decomposes_into_the_normalized_world(tmp_path):
    rng = np.random.default_rng(2)
    (tmp_path / "image").mkdir()
    data, expected = {}, []
    scale, offset = 150.0, np.array([10.0, -20.0, 600.0])
    scale_mat = np.diag([scale, scale, scale, 1.0])
    scale_mat[:3, 3] = offset
    for i in range(3):
        K = np.array([[2890.0 + i, 0.5, 823.0], [0, 2880.0, 619.0], [0, 0, 1]])
        R = Rotation.from_euler("xyz", rng.uniform(-0.3, 0.3, 3)).as_matrix()
        C = offset + scale * np.array([0.0, 0.0, -3.0]) + rng.normal(0, 20, 3)
        t = -R @ C
        world_mat = np.eye(4)
        world_mat[:3] = K @ np.column_stack([R, t])
        data[f"world_mat_{i}"] = world_mat * 7.0  # arbitrary projective scale
        data[f"scale_mat_{i}"] = scale_mat
        expected.append((K, R, (R @ offset + t) / scale))
        Image.fromarray(_textured(48, 64, i)).save(tmp_path / "image" / f"{i:06d}.png")
    np.savez(tmp_path / "cameras.npz", **data)
    assert detect_format(tmp_path) == "dtu"
    scene, _ = import_dtu(tmp_path, tmp_path / "out", QUIET)
    for view, (K, R, t) in zip(scene.views, expected, strict=True):
        np.testing.assert_allclose(view.K, K, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(view.w2c[:3, :3], R, atol=1e-9)
        np.testing.assert_allclose(view.w2c[:3, 3], t, atol=1e-9)
        assert view.near < np.linalg.norm(t) < view.far  # the unit sphere's centre lies between


# ------------------------------------------------------------------------------------- RE10K
def _jpeg(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def _example(key: str, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        R = Rotation.from_euler("xyz", rng.uniform(-0.2, 0.2, 3)).as_matrix()
        t = np.array([0.1 * i, 0.0, 0.05 * i])
        cams.append([0.9 + 0.01 * i, 1.6, 0.5, 0.49, 0.0, 0.0, *np.column_stack([R, t]).ravel()])
    images = [torch.frombuffer(bytearray(_jpeg(_textured(36, 64, seed * 10 + i))), dtype=torch.uint8)
              for i in range(n)]
    return {"url": f"https://example.invalid/{key}", "timestamps": torch.arange(n, dtype=torch.int64) * 33366 + 1000,
            "cameras": torch.tensor(cams, dtype=torch.float32), "images": images, "key": key}


def test_re10k_chunk_reimports_exactly(tmp_path):
    stage = tmp_path / "test"
    stage.mkdir()
    examples = [_example("5aca87f95a9412c6", 3, 1), _example("00000000000000ab", 2, 2)]
    torch.save(examples, stage / "000000.torch")
    (stage / "index.json").write_text(json.dumps({ex["key"]: "000000.torch" for ex in examples}))
    assert detect_format(stage) == "re10k"
    scene, _ = import_re10k(stage, tmp_path / "one", ImportOptions(scene="5aca87f95a9412c6", progress=False))
    ex = examples[0]
    assert len(scene) == 3
    for i, view in enumerate(scene.views):
        row = ex["cameras"][i].to(torch.float64).numpy()
        assert (scene.root / view.image).read_bytes() == ex["images"][i].numpy().tobytes()
        assert (view.width, view.height) == (64, 36)
        np.testing.assert_array_equal(view.K, [[row[0] * 64, 0, row[2] * 64], [0, row[1] * 36, row[3] * 36], [0, 0, 1]])
        np.testing.assert_array_equal(view.w2c[:3], row[6:].reshape(3, 4))
        assert view.name == str(int(ex["timestamps"][i]))
    assert scene.provenance["url"] == ex["url"]
    # Without a key, every scene goes into its own sub-folder.
    import_re10k(stage, tmp_path / "all", QUIET)
    assert {p.name for p in (tmp_path / "all").iterdir() if p.is_dir()} == {ex["key"] for ex in examples}
    assert len(Scene.load(tmp_path / "all" / "00000000000000ab")) == 2


def test_re10k_unknown_key_and_bad_chunk(tmp_path):
    stage = tmp_path / "s"
    stage.mkdir()
    (stage / "000000.torch").write_bytes(b"not a torch file")
    (stage / "index.json").write_text(json.dumps({"abc": "000000.torch"}))
    with pytest.raises(IngestError, match="not in index.json"):
        import_re10k(stage, tmp_path / "o", ImportOptions(scene="zzz", progress=False))
    with pytest.raises(IngestError, match=r"000000\.torch: cannot read the chunk"):
        import_re10k(stage, tmp_path / "o", QUIET)
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------- shared behaviour
def test_importers_refuse_an_existing_output(tmp_path):
    (tmp_path / "x_par.txt").write_text("0\n")
    (tmp_path / "out").mkdir()
    with pytest.raises(OutputExistsError, match="--overwrite"):
        import_middlebury(tmp_path, tmp_path / "out", QUIET)


def test_detect_format_refuses_a_scene_and_an_empty_folder(tmp_path):
    (tmp_path / "scene.json").write_text('{"views": []}')
    with pytest.raises(IngestError, match="already a PointWeave Scene"):
        detect_format(tmp_path)
    (tmp_path / "e").mkdir()
    with pytest.raises(IngestError, match="empty"):
        detect_format(tmp_path / "e")
    (tmp_path / "clip.MP4").write_bytes(b"")
    assert detect_format(tmp_path / "clip.MP4") == "video"
    Image.fromarray(_textured(8, 8, 0)).save(tmp_path / "e" / "a.jpg")
    assert detect_format(tmp_path / "e") == "photos"


def _middlebury_folder(folder: Path, n: int = 3) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    lines = [str(n)]
    for i in range(n):
        Image.fromarray(_textured(48, 64, i)).save(folder / f"v{i}.png")
        R = Rotation.from_euler("y", 10 * i, degrees=True).as_matrix()
        K = [60, 0, 32, 0, 60, 24, 0, 0, 1]
        lines.append(" ".join(map(str, [f"v{i}.png", *K, *R.ravel(), 0, 0, 2])))
    (folder / "m_par.txt").write_text("\n".join(lines) + "\n")


def test_unreadable_dataset_images_are_skipped_with_a_warning(tmp_path):
    _middlebury_folder(tmp_path / "ds")
    (tmp_path / "ds" / "v1.png").write_bytes(b"garbage")  # header unreadable
    data = (tmp_path / "ds" / "v2.png").read_bytes()
    (tmp_path / "ds" / "v2.png").write_bytes(data[: len(data) // 2])  # header fine, pixels truncated
    with pytest.warns(UserWarning) as caught:
        scene, report = import_middlebury(tmp_path / "ds", tmp_path / "out", QUIET)
    assert [v.name for v in scene.views] == ["v0.png"] and report.images_registered == 1
    text = " ".join(str(w.message) for w in caught)
    assert "v1.png: skipped" in text and "v2.png: skipped" in text
    assert {s["file"].rsplit("/", 1)[-1] for s in report.skipped} == {"v1.png", "v2.png"}


def test_overwrite_replaces_the_whole_output_and_leaves_no_temporaries(tmp_path):
    _middlebury_folder(tmp_path / "ds")
    import_middlebury(tmp_path / "ds", tmp_path / "out", QUIET)
    (tmp_path / "out" / "stale.txt").write_text("from an older run")
    scene, _ = import_middlebury(tmp_path / "ds", tmp_path / "out", QUIET, overwrite=True)
    assert len(scene) == 3 and not (tmp_path / "out" / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "out"]


def test_cli_ingests_detects_the_format_and_prints_the_report_as_json(tmp_path, capsys):
    from pipelines.cli import main

    _middlebury_folder(tmp_path / "ds")
    rc = main(["ingest", str(tmp_path / "ds"), "-o", str(tmp_path / "scene"), "--quiet", "--json",
               "--resolution", "32"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["format"] == "middlebury" and report["images_registered"] == 3
    scene = Scene.load(tmp_path / "scene")
    assert all(max(v.width, v.height) == 32 for v in scene.views)
    np.testing.assert_allclose(scene.views[0].K[0, 0], 60 * 32 / 64)  # K follows the resize
    assert main(["ingest", str(tmp_path / "ds"), "-o", str(tmp_path / "scene"), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
