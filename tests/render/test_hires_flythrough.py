"""Fly-throughs above the encode size: the network at the working size, the detail from the photos; the
default video size from the photos."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipelines.render.config import MAX_VIDEO_LONG_SIDE, FlythroughConfig
from pipelines.render.context_render import working_size
from pipelines.render.flythrough import run_flythrough
from pipelines.render.inputs import default_video_size
from pipelines.render.photo_cache import PhotoCache, photo_size
from pointweave.scene import Scene
from synth.scenes import ProceduralConfig, write_scene


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """6 procedural photos of 96x128 (larger than the 32x40 the tests encode at)."""
    root = tmp_path_factory.mktemp("hires")
    write_scene(5, root / "scene", ProceduralConfig(size=(96, 128), regime_weights={"orbit": 1.0}, supersample=1),
                num_views=6)
    return root / "scene"


def _frames(folder) -> np.ndarray:
    import imageio.v3 as iio

    return np.stack([iio.imread(p) for p in sorted(folder.glob("frame_*.png"))]).astype(np.float32) / 255


def _run(scene_dir, out, **kw):
    cfg = dict(frames=6, encode_size=(32, 40), trajectory="interpolate", output_format="images", progress=False,
               overwrite=True)
    cfg.update(kw)
    return run_flythrough(scene_dir, out, FlythroughConfig(**cfg))


def test_working_size_keeps_the_aspect_at_the_encode_long_side():
    assert working_size((720, 1280), (192, 256)) == (144, 256)
    assert working_size((1280, 720), (256, 192)) == (256, 144)
    assert working_size((168, 256), (168, 256)) is None  # not larger: rendered directly
    assert working_size((100, 120), (192, 256)) is None


def test_default_video_size_is_the_photos_up_to_1280():
    for hw, expected in [((487, 659), (488, 660)), ((1080, 1920), (720, 1280)), ((3000, 4000), (960, 1280)),
                         ((120, 160), (120, 160)), ((1920, 1080), (1280, 720))]:
        got = default_video_size(FlythroughConfig(), hw, (192, 256))
        assert got == expected and max(got) <= MAX_VIDEO_LONG_SIDE and got[0] % 2 == 0 == got[1] % 2
    assert default_video_size(FlythroughConfig(detail="off"), (1080, 1920), (144, 256)) == (144, 256)


def test_photo_cache_fits_photos_and_keeps_the_most_recent(scene_dir):
    scene = Scene.load(scene_dir)
    size = photo_size((32, 40), (96, 120), (scene.views[0].height, scene.views[0].width))
    assert size == (96, 120)
    cache = PhotoCache(scene, size, capacity=2)
    images, K = cache.stack([0, 1])
    assert images.shape == (1, 2, 3, 96, 120) and K.shape == (1, 2, 3, 3)
    assert 0.0 <= float(images.min()) and float(images.max()) <= 1.0
    cache.get(2)
    assert list(cache._photos) == [1, 2]  # 0 evicted, the least recently used
    # never larger than the Scene's photos, never smaller than the encode size
    assert photo_size((32, 40), (960, 1200), (96, 128)) == (96, 120)
    assert photo_size((32, 40), (16, 20), (96, 128)) == (32, 40)
    # held oversampled: fitted to the size (no finer detail than it holds), then enlarged with Lanczos
    big = PhotoCache(scene, (48, 60), oversample=1.5)
    assert big.fit_size == (48, 60) and big.size == (72, 90)
    image, K = big.get(0)
    small_image, small_K = PhotoCache(scene, (48, 60)).get(0)
    assert image.shape == (3, 72, 90) and torch.allclose(K[:2], small_K[:2] * 1.5, rtol=1e-4, atol=1e-3)
    assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0
    # the copy holds the fitted photo's content: shrunk back it is that photo
    back = torch.nn.functional.interpolate(image[None], size=(48, 60), mode="area")[0]
    assert float((back - small_image).abs().mean()) < 0.02


@pytest.mark.slow
def test_transfer_renders_at_the_working_size_and_is_sharper_than_upsampling(scene_dir, tmp_path):
    size = (96, 120)
    lifted = _run(scene_dir, tmp_path / "lifted", size=size)
    direct = _run(scene_dir, tmp_path / "direct", size=size, detail="off")
    assert lifted["video_size"] == list(size) == direct["video_size"]
    assert lifted["model_render_stages_s"]["detail"] > 0 and "detail" not in direct["model_render_stages_s"]
    a, b = _frames(tmp_path / "lifted"), _frames(tmp_path / "direct")
    assert a.shape == b.shape == (6, 96, 120, 3)
    assert np.isfinite(a).all() and 0.02 < float(np.abs(a - b).mean()) < 0.3  # the same scene, not the same pixels

    def laplacian_energy(frames: np.ndarray) -> float:
        gray = torch.from_numpy(frames.mean(-1))[:, None]
        kernel = torch.tensor([[0, 1, 0], [1, -4, 1], [0, 1, 0]], dtype=torch.float32).view(1, 1, 3, 3)
        return float(torch.nn.functional.conv2d(gray, kernel).var())

    photos = Scene.load(scene_dir)
    photo = np.stack([photos.load_image(i) for i in range(len(photos))])
    assert laplacian_energy(a) > 1.2 * laplacian_energy(b)
    assert laplacian_energy(a) < 3.0 * laplacian_energy(photo)  # detail from the photos, not noise


@pytest.mark.slow
def test_dominant_blend_is_close_to_lifting_each_set(scene_dir, tmp_path, monkeypatch):
    from pointweave.model import detail

    default = detail.DETAIL_LEVELS["transfer"]
    assert default.blend == "dominant"  # the default: one transfer a frame
    monkeypatch.setitem(detail.DETAIL_LEVELS, "transfer", dataclasses.replace(default, blend="each"))
    each = _run(scene_dir, tmp_path / "each", size=(96, 120))
    monkeypatch.setitem(detail.DETAIL_LEVELS, "transfer", default)
    _run(scene_dir, tmp_path / "dominant", size=(96, 120))
    assert each["context"]["blended_frames"] > 0
    a, b = _frames(tmp_path / "each"), _frames(tmp_path / "dominant")
    assert float(np.abs(a - b).mean()) < 0.05  # blend frames differ only by the lighter set's detail
    differs = np.abs(a - b).reshape(len(a), -1).max(axis=1) > 0
    # the frames from one set are the same pixels; the blended ones are not
    assert int(differs.sum()) == each["context"]["blended_frames"], (differs, each["context"])


def test_detail_flag_is_refused_in_one_line_when_unknown():
    from pipelines.render.config import FlythroughError

    with pytest.raises(FlythroughError, match="--detail must be one of off, transfer"):
        FlythroughConfig(detail="sharp")
