"""Fuzzing the parsers of user files: any input parses into something valid or raises the
project's own error type (PointWeaveError), never an unhandled exception."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from pointweave.errors import PointWeaveError

FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.integers(-10**6, 10**6))
json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=8)),
    lambda children: st.one_of(st.lists(children, max_size=5), st.dictionaries(st.text(max_size=6), children,
                                                                                max_size=5)),
    max_leaves=20)
matrix_like = st.one_of(json_values, st.lists(st.lists(numbers, min_size=0, max_size=5), min_size=0, max_size=5))


def _folder_with_images(n: int = 2) -> Path:
    root = Path(tempfile.mkdtemp(prefix="pw_fuzz_"))
    (root / "images").mkdir()
    for i in range(n):
        Image.fromarray(np.full((8, 8, 3), 40 * i, np.uint8)).save(root / "images" / f"{i:04d}.png")
    return root


def _expect_valid_or_own_error(fn) -> None:
    try:
        fn()
    except PointWeaveError as err:
        assert "\n" not in str(err).strip()


@FUZZ
@given(frames=st.lists(st.fixed_dictionaries({"file_path": st.sampled_from(["images/0000.png", "images/0001.png",
                                                                             "../x.png", 3, None]),
                                               "transform_matrix": matrix_like}), max_size=3),
       meta=st.dictionaries(st.sampled_from(["fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "camera_angle_x"]), numbers))
def test_transforms_json(frames, meta):
    from ingest.formats.transforms_json import import_transforms_json
    from pointweave.scene import Scene

    root = _folder_with_images()
    try:
        (root / "transforms.json").write_text(json.dumps({**meta, "frames": frames}))
        out = root / "scene"
        _expect_valid_or_own_error(lambda: (import_transforms_json(root, out), Scene.load(out)))
    finally:
        shutil.rmtree(root, ignore_errors=True)


@FUZZ
@given(lines=st.lists(st.lists(st.one_of(st.sampled_from(["0000.png", "0001.png", "x"]),
                                         numbers.map(str)), max_size=24), max_size=3))
def test_middlebury_par(lines):
    from ingest.formats.middlebury import import_middlebury
    from pointweave.scene import Scene

    root = _folder_with_images()
    try:
        for f in (root / "images").iterdir():
            shutil.move(f, root / f.name)
        (root / "fuzz_par.txt").write_text("\n".join(" ".join(t) for t in lines))
        out = root / "scene"
        _expect_valid_or_own_error(lambda: (import_middlebury(root, out), Scene.load(out)))
    finally:
        shutil.rmtree(root, ignore_errors=True)


@FUZZ
@given(shape=st.tuples(st.integers(0, 4), st.sampled_from([0, 5, 15, 17, 18])),
       fill=st.sampled_from([0.0, 1.0, np.nan, np.inf, -5.0, "random"]))
def test_llff_poses_bounds(shape, fill):
    from ingest.formats.llff import import_llff
    from pointweave.scene import Scene

    root = _folder_with_images()
    try:
        data = np.random.default_rng(0).normal(size=shape) if fill == "random" else np.full(shape, fill)
        np.save(root / "poses_bounds.npy", data)
        out = root / "scene"
        _expect_valid_or_own_error(lambda: (import_llff(root, out), Scene.load(out)))
    finally:
        shutil.rmtree(root, ignore_errors=True)


@FUZZ
@given(world=st.one_of(matrix_like, st.lists(numbers, min_size=16, max_size=16)),
       scale=st.one_of(matrix_like, st.lists(numbers, min_size=16, max_size=16)))
def test_dtu_cameras_npz(world, scale):
    from ingest.formats.dtu import import_dtu
    from pointweave.scene import Scene

    root = _folder_with_images()
    try:
        arrays = {}
        for i in range(2):
            for key, value in (("world_mat", world), ("scale_mat", scale)):
                try:
                    arr = np.asarray(value, dtype=np.float64)
                except (TypeError, ValueError):
                    arr = np.zeros(3)
                if arr.size == 16:
                    arr = arr.reshape(4, 4)
                arrays[f"{key}_{i}"] = arr
        np.savez(root / "cameras.npz", **arrays)
        out = root / "scene"
        _expect_valid_or_own_error(lambda: (import_dtu(root, out), Scene.load(out)))
    finally:
        shutil.rmtree(root, ignore_errors=True)


@FUZZ
@given(text=st.lists(st.lists(st.one_of(st.sampled_from(["PINHOLE", "SIMPLE_RADIAL", "0000.png", "#"]),
                                        numbers.map(str)), max_size=12), max_size=4))
def test_colmap_text_model(text):
    from ingest.formats.colmap_model import import_colmap
    from pointweave.scene import Scene

    root = _folder_with_images()
    try:
        model = root / "sparse" / "0"
        model.mkdir(parents=True)
        body = "\n".join(" ".join(t) for t in text)
        (model / "cameras.txt").write_text(body)
        (model / "images.txt").write_text(body + "\n\n")
        (model / "points3D.txt").write_text("")
        out = root / "scene"
        _expect_valid_or_own_error(lambda: (import_colmap(root, out), Scene.load(out)))
    finally:
        shutil.rmtree(root, ignore_errors=True)


@FUZZ
@given(doc=st.one_of(json_values, st.fixed_dictionaries(
    {"render_height": numbers, "render_width": numbers,
     "camera_path": st.lists(st.fixed_dictionaries({"camera_to_world": st.one_of(
         matrix_like, st.lists(numbers, min_size=16, max_size=16)), "fov": numbers, "aspect": numbers}),
         max_size=3)})))
def test_camera_path_json(tmp_path_factory, doc):
    from pipelines.render.camera_files import load_camera_path

    path = tmp_path_factory.mktemp("cp") / "camera_path.json"
    path.write_text(json.dumps(doc))

    def parse():
        w2c, K, size = load_camera_path(path)
        assert np.all(np.isfinite(np.asarray(w2c))) and np.all(np.isfinite(np.asarray(K)))
        assert size[0] > 0 and size[1] > 0

    _expect_valid_or_own_error(parse)


@FUZZ
@given(views=st.lists(st.dictionaries(st.sampled_from(["name", "image", "width", "height", "K", "w2c", "near",
                                                        "far", "depth"]), matrix_like), min_size=0, max_size=3),
       version=st.sampled_from([1, 2, "1", None]))
def test_scene_json(tmp_path_factory, views, version):
    from pointweave.scene import Scene

    root = tmp_path_factory.mktemp("scene")
    (root / "scene.json").write_text(json.dumps({"schema": "pointweave.scene", "version": version, "views": views}))
    _expect_valid_or_own_error(lambda: Scene.load(root))


@pytest.fixture(scope="module")
def exported_ply(tmp_path_factory):
    import torch

    from pointweave.model import PointWeave
    from pointweave.ply import save_ply
    from pointweave.scene import Scene
    from pointweave.views import prepare_views
    from synth.scenes import ProceduralConfig, write_scene

    root = tmp_path_factory.mktemp("ply")
    write_scene(2, root / "scene", ProceduralConfig(size=(32, 32)), num_views=3)
    ctx, _, sim = prepare_views(Scene.load(root / "scene"), [0, 2], size=(32, 32))
    torch.manual_seed(0)
    with torch.no_grad():
        points = PointWeave("cpu").eval().encode(ctx)
    ply, sidecar, _ = save_ply(points, root / "points.ply", sim, preset="cpu")
    return ply, sidecar


@FUZZ
@given(key=st.text(min_size=1, max_size=12), value=json_values, drop=st.booleans())
def test_ply_sidecar(exported_ply, key, value, drop):
    from pointweave.ply import load_ply

    ply, sidecar = exported_ply
    original = sidecar.read_text()
    try:
        data = json.loads(original)
        keys = list(data)
        target = keys[hash(key) % len(keys)]
        if drop:
            data.pop(target)
        else:
            data[target] = value
        sidecar.write_text(json.dumps(data))
        _expect_valid_or_own_error(lambda: load_ply(ply))
    finally:
        sidecar.write_text(original)


def test_transforms_json_paths_cannot_leave_the_dataset_folder(tmp_path):
    from ingest.formats.transforms_json import import_transforms_json

    root = _folder_with_images()
    try:
        outside = Path(tempfile.mkdtemp(prefix="pw_outside_"))
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(outside / "secret.png")
        frame = {"file_path": str(outside / "secret.png"), "transform_matrix": np.eye(4).tolist()}
        (root / "transforms.json").write_text(json.dumps({"fl_x": 8, "fl_y": 8, "cx": 4, "cy": 4,
                                                         "frames": [frame, dict(frame, file_path="../x.png")]}))
        with pytest.raises(PointWeaveError, match="leaves the dataset folder"):
            import_transforms_json(root, tmp_path / "scene")
        assert not (tmp_path / "scene").exists()
    finally:
        shutil.rmtree(root, ignore_errors=True)
        shutil.rmtree(outside, ignore_errors=True)
