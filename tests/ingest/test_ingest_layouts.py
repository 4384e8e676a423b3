"""Photo layouts and limits: the bounded decode of big photos, nested camera folders, --min-registered."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from ingest.errors import IngestError
from ingest.photo_load import load_bounded
from ingest.photos import SfMConfig, required_registered
from ingest.writer import working_size
from pointweave.images import load_image


def _photo(path, w, h, seed=0, orientation=None, fmt="JPEG"):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (max(2, h // 16), max(2, w // 16), 3), dtype=np.uint8)
    pixels = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)  # smooth: resampling-comparable
    img = Image.fromarray(pixels)
    kwargs = {}
    if orientation is not None:
        exif = Image.Exif()
        exif[0x0112] = orientation
        kwargs["exif"] = exif.tobytes()
    img.save(path, format=fmt, quality=95, **kwargs) if fmt == "JPEG" else img.save(path, format=fmt, **kwargs)
    return path


@settings(max_examples=12, deadline=None)
@given(w=st.integers(17, 900), h=st.integers(17, 900), cap=st.integers(64, 1000),
       orientation=st.sampled_from([None, 1, 3, 6, 8]), fmt=st.sampled_from(["JPEG", "PNG"]))
def test_bounded_decode_matches_the_full_decode(tmp_path_factory, w, h, cap, orientation, fmt):
    path = _photo(tmp_path_factory.mktemp("p") / f"x.{fmt.lower()}", w, h, orientation=orientation, fmt=fmt)
    small, (w0, h0) = load_bounded(path, cap)
    full = load_image(path)
    assert (h0, w0) == full.shape[:2]  # the upright size, EXIF rotation applied
    tw, th = working_size(w0, h0, cap)
    assert small.shape == (th, tw, 3) and small.dtype == np.uint8
    if min(tw, th) < 8:
        return  # a sliver a few pixels across: resampling methods differ more than the picture does
    reference = cv2.resize((full * 255).astype(np.float32), (tw, th), interpolation=cv2.INTER_AREA)
    # DCT-domain scaling differs from area resampling by a few levels; a wrong rotation by ~60. A
    # frame under ~24 px across keeps too little of the texture for a fixed bound (w=73, h=817 at
    # cap 84: 20 levels), so there it must be much closer to the right picture than to the turned one
    err = np.abs(small.astype(np.float32) - reference).mean()
    turned = np.abs(small.astype(np.float32) - reference[::-1, ::-1]).mean()
    if min(tw, th) >= 24:
        assert err < 15.0
    else:
        assert err < 0.75 * turned and err < 30.0


def test_a_big_jpeg_is_decoded_at_reduced_scale(tmp_path, monkeypatch):
    path = _photo(tmp_path / "big.jpg", 4000, 3000)
    from PIL import JpegImagePlugin

    seen = {}
    real = JpegImagePlugin.JpegImageFile.draft

    def spy(self, mode, size):
        out = real(self, mode, size)
        seen["size"] = self.size
        return out

    monkeypatch.setattr(JpegImagePlugin.JpegImageFile, "draft", spy)
    small, _ = load_bounded(path, 800)
    assert small.shape == (600, 800, 3)
    assert seen["size"][0] <= 1000  # decoded at 1/4 (1000x750), not 4000x3000


def test_unreadable_and_deep_images(tmp_path):
    from pointweave.errors import ImageError

    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    with pytest.raises(ImageError, match="bad.jpg"):
        load_bounded(tmp_path / "bad.jpg", 100)
    deep = (np.linspace(0, 65535, 40 * 30 * 3) .reshape(30, 40, 3)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    small, size = load_bounded(tmp_path / "deep.png", 20)
    assert size == (40, 30) and small.shape == (15, 20, 3) and small.max() > 200  # 16 bits scaled, not clipped


@pytest.mark.parametrize("need, photos, expected", [(2, 10, 2), (1, 10, 2), (20, 100, 20), (0.8, 10, 8),
                                                    (0.75, 9, 7), (1.0, 9, 9), (0.01, 5, 2)])
def test_required_registered(need, photos, expected):
    assert required_registered(SfMConfig(min_registered=need), photos) == expected


@pytest.mark.parametrize("bad", [0, -1, 0.0, 1.5, float("nan"), "0.8", True])
def test_min_registered_is_checked(bad):
    with pytest.raises(IngestError, match="--min-registered"):
        SfMConfig(min_registered=bad)


@pytest.mark.slow
def test_demanding_more_registered_photos_than_exist_fails_in_one_line(synth_photo_folder, tmp_path):
    from ingest.photos import ingest_photos

    with pytest.raises(IngestError, match=r"fewer than --min-registered asks \(9\)") as err:
        config = SfMConfig(progress=False, num_threads=1, min_registered=9)
        ingest_photos(synth_photo_folder, tmp_path / "scene", config)
    assert "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []  # nothing half-written


@pytest.mark.slow
def test_nested_camera_folders_get_their_own_intrinsics(synth_photo_folder, tmp_path):
    import warnings

    from ingest import ingest_any

    rig = tmp_path / "rig"
    for k, path in enumerate(sorted(synth_photo_folder.iterdir())):
        target = rig / ("cam_a" if k % 2 == 0 else "cam_b") / path.name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(path.read_bytes())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene, report = ingest_any(rig, tmp_path / "scene", sfm=SfMConfig(progress=False, num_threads=1))
    assert report.details["camera_folders"] == ["cam_a", "cam_b"]
    assert report.details["num_cameras"] == 2  # same size, but one camera per folder
    assert len(scene) >= 4 and all(v.name.startswith(("cam_a_", "cam_b_")) for v in scene.views)


def test_in_memory_exif_orientation_fixture_is_rotated():
    buf = io.BytesIO()
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.new("RGB", (40, 20)).save(buf, format="JPEG", exif=exif.tobytes())
    assert Image.open(io.BytesIO(buf.getvalue())).getexif()[0x0112] == 6


@pytest.mark.parametrize("mode, photos, runs", [("exhaustive", 8, True), ("exhaustive", 60, True),
                                                ("exhaustive", 61, False), ("sequential", 100, True)])
def test_wide_baseline_pass_only_where_it_pays(monkeypatch, mode, photos, runs):
    import ingest.sfm as P

    class Model:
        def num_reg_images(self):
            return photos - 1  # one photo left out

    calls = []
    monkeypatch.setattr(P, "_map", lambda *a, **k: Model())
    monkeypatch.setattr(P, "_wide_baseline_pass", lambda *a, **k: calls.append(mode) or Model())
    from ingest.report import IngestReport

    P.map_with_retries(None, None, None, None, [None] * photos, mode, SfMConfig(progress=False),
                       IngestReport(source="x", format="photos"))
    assert bool(calls) == runs
