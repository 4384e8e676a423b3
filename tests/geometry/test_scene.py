"""Scene format: exact round trip, validation errors naming file and view, image modes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from geometry_strategies import intrinsics, w2c_matrices
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from pointweave.cameras import camera_centres, project
from pointweave.errors import ImageError, SceneError
from pointweave.images import load_image
from pointweave.scene import Scene, View
from pointweave.views import prepare_views


def _make_scene(root: Path, n: int = 3, size=(24, 32), seed: int = 0) -> Scene:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True, exist_ok=True)
    views = []
    for i in range(n):
        img = (rng.random((size[0], size[1], 3)) * 255).astype(np.uint8)
        Image.fromarray(img).save(root / "images" / f"v{i}.png")
        w2c = np.eye(4)
        w2c[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.2, size=3)).as_matrix()
        w2c[:3, 3] = rng.normal(size=3) + [0, 0, 4]
        K = np.array([[30.0, 0, size[1] / 2], [0, 31.0, size[0] / 2], [0, 0, 1]])
        views.append(View(f"v{i}", f"images/v{i}.png", size[1], size[0], K, w2c, 0.5 + i, 10.0 + i))
    scene = Scene(root, views, {"importer": "test", "source": str(root)})
    scene.save()
    return scene


@given(K=intrinsics(), w2c=w2c_matrices(1e4), near=st.floats(1e-6, 1e3), span=st.floats(1e-6, 1e6))
def test_save_load_is_exact(tmp_path_factory, K, w2c, near, span):
    root = tmp_path_factory.mktemp("scene")
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(root / "a.png")
    view = View("a", "a.png", 64, 48, K.numpy(), w2c.numpy(), near, near + span, None)
    Scene(root, [view], {"importer": "test"}).save()
    back = Scene.load(root).views[0]
    assert np.array_equal(back.K, view.K) and np.array_equal(back.w2c, view.w2c)
    assert back.near == view.near and back.far == view.far and back.name == "a"


def _edit(root: Path, fn) -> None:
    data = json.loads((root / "scene.json").read_text())
    fn(data)
    (root / "scene.json").write_text(json.dumps(data))


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d["views"][1].pop("K"), r"view 1 \(v1\): missing required key 'K'"),
        (lambda d: d["views"][1].update(image="images/missing.png"),
         r"view 1 \(v1\): image 'images/missing.png' not found"),
        (lambda d: d["views"][2].update(width=99),
         r"view 2 \(v2\): image 'images/v2.png' is 32x24 but scene.json says 99x24"),
        (lambda d: d["views"][0]["w2c"][0].__setitem__(3, float("nan")), r"view 0 \(v0\): w2c contains NaN"),
        (lambda d: d["views"][0]["w2c"][0].__setitem__(0, 2.0), r"view 0 \(v0\): w2c is not rigid"),
        (lambda d: d["views"][1]["K"][0].__setitem__(0, -5.0), r"view 1 \(v1\): K has a non-positive focal"),
        (lambda d: d["views"][1].update(K="eye"), r"view 1 \(v1\): 'K' must be"),
        (lambda d: d["views"][1].update(width="wide"), r"'width' must be a number"),
        (lambda d: d["views"][1].update(near=5.0, far=1.0), r"far \(1\) must be greater than near \(5\)"),
        (lambda d: d["views"][1].update(image="../../etc/passwd"), r"leaves the scene folder"),
        (lambda d: d["views"][1].update(image="/etc/passwd"), r"must be relative"),
        (lambda d: d.update(version=7), r"unsupported version 7"),
        (lambda d: d.update(views=[]), r"'views' must be a non-empty list"),
        (lambda d: d["views"][1].update(name="v0"), r"view name 'v0' appears more than once"),
    ],
)
def test_validation_errors_name_file_and_view(tmp_path, edit, message):
    _make_scene(tmp_path)
    _edit(tmp_path, edit)
    with pytest.raises(SceneError, match=message) as err:
        Scene.load(tmp_path)
    assert str(tmp_path / "scene.json") in str(err.value)
    assert "\n" not in str(err.value)


def test_flipped_rotation_is_not_rigid(tmp_path):
    _make_scene(tmp_path)
    _edit(tmp_path, lambda d: d["views"][0].update(w2c=np.diag([1.0, 1.0, -1.0, 1.0]).tolist()))
    with pytest.raises(SceneError, match=r"det R = -1"):
        Scene.load(tmp_path)


def test_bad_json_and_missing_file(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        Scene.load(tmp_path)
    (tmp_path / "scene.json").write_text("{not json")
    with pytest.raises(SceneError, match="not valid JSON"):
        Scene.load(tmp_path)


def test_select_and_index(tmp_path):
    scene = _make_scene(tmp_path, n=4)
    sub = scene.select([3, 1])
    assert [v.name for v in sub.views] == ["v3", "v1"]
    assert scene.index_of("v2") == 2
    with pytest.raises(SceneError, match="out of range"):
        scene.select([9])
    assert np.allclose(scene.centers()[0], camera_centres(torch.from_numpy(scene.views[0].w2c)).numpy())


def test_prepare_views_crops_resizes_and_normalizes(tmp_path):
    scene = _make_scene(tmp_path, n=4)
    ctx, tgt, sim = prepare_views(scene, [0, 2], [1, 3], size=(16, 16))
    assert ctx.images.shape == (1, 2, 3, 16, 16) and tgt.images.shape == (1, 2, 3, 16, 16)
    assert torch.allclose(ctx.cameras.w2c[0, 0], torch.eye(4), atol=1e-6)
    assert torch.allclose(ctx.near[0], torch.tensor([0.5, 2.5]) / sim.scale)
    # a world point projects to the same place in the original image and (after crop+resize) in the new one
    view = scene.views[1]
    point = torch.from_numpy(camera_centres(torch.from_numpy(view.w2c)).numpy() + 4 * view.w2c[2, :3])
    px, _ = project(point[None], torch.from_numpy(view.K), torch.from_numpy(view.w2c))
    px_new, _ = project(sim.points_to_normalized(point[None]).float(), tgt.cameras.K[0, 0], tgt.cameras.w2c[0, 0])
    scale = 16 / 24  # 32x24 -> centre crop 24x24 -> 16x16
    expected = (px[0] - torch.tensor([4.0, 0.0], dtype=torch.float64)) * scale
    assert torch.allclose(px_new[0].double(), expected, atol=1e-3)


# ----------------------------------------------------------------- images
def test_image_modes_load_as_float_rgb(tmp_path):
    rgb = (np.arange(6 * 4 * 3).reshape(6, 4, 3) * 3 % 256).astype(np.uint8)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    Image.fromarray(rgb[..., 0]).save(tmp_path / "gray.png")
    rgba = np.concatenate([rgb, np.full((6, 4, 1), 255, np.uint8)], axis=-1)
    rgba[0, 0, 3] = 0
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    Image.fromarray(rgb).convert("P").save(tmp_path / "palette.png")
    Image.fromarray(rgb).convert("CMYK").save(tmp_path / "cmyk.jpg", quality=100)
    gray16 = (np.arange(24).reshape(6, 4) * 2000).astype(np.uint16)
    Image.fromarray(gray16).save(tmp_path / "gray16.png")
    import cv2

    rgb16 = (rgb.astype(np.uint16) * 257 + 3)
    cv2.imwrite(str(tmp_path / "rgb16.png"), rgb16[..., ::-1])

    ref = rgb.astype(np.float32) / 255
    for name in ("rgb.png", "gray.png", "rgba.png", "palette.png", "cmyk.jpg", "gray16.png", "rgb16.png"):
        img = load_image(tmp_path / name)
        assert img.shape == (6, 4, 3) and img.dtype == np.float32, name
        assert 0.0 <= img.min() and img.max() <= 1.0, name
    assert np.allclose(load_image(tmp_path / "rgb.png"), ref)
    assert np.allclose(load_image(tmp_path / "gray.png")[..., 1], ref[..., 0])
    assert np.allclose(load_image(tmp_path / "rgba.png")[0, 0], 0.0)
    assert np.allclose(load_image(tmp_path / "rgba.png")[1:], ref[1:])
    assert np.allclose(load_image(tmp_path / "gray16.png")[..., 0], gray16 / 65535.0, atol=1e-6)
    assert np.allclose(load_image(tmp_path / "rgb16.png"), rgb16 / 65535.0, atol=1e-6)
    assert np.abs(load_image(tmp_path / "cmyk.jpg") - ref).mean() < 0.05


def test_exif_orientation_is_applied(tmp_path):
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[0, 0] = 255  # top-left red marker
    img = Image.fromarray(rgb)
    exif = img.getexif()
    exif[0x0112] = 6  # the viewer rotates 90° clockwise
    img.save(tmp_path / "rot.jpg", exif=exif.tobytes(), quality=100)
    out = load_image(tmp_path / "rot.jpg")
    assert out.shape == (6, 4, 3)
    assert out[0, -1, 0] > 0.8  # the marker moved to the top-right
    from pointweave.images import image_size

    assert image_size(tmp_path / "rot.jpg") == (6, 4)


def test_broken_images_raise_naming_the_file(tmp_path):
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / "ok.jpg")
    data = (tmp_path / "ok.jpg").read_bytes()
    (tmp_path / "trunc.jpg").write_bytes(data[: len(data) // 3])
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.jpg").write_text("hello")
    for name in ("trunc.jpg", "empty.png", "text.jpg", "absent.png"):
        with pytest.raises(ImageError, match=name):
            load_image(tmp_path / name)
