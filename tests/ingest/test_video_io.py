"""MP4 writer: H.264 read back with the right frames and size; interrupted writes leave nothing."""

from __future__ import annotations

import signal

import imageio_ffmpeg
import numpy as np
import pytest
import torch

from pipelines.render.video import VideoWriter, contact_sheet, read_video_info, save_contact_sheet
from pointweave.errors import OutputExistsError
from pointweave.images import load_image


def gradient_frame(i: int, h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([(xx + 3 * i) % w / w, yy / h, np.full_like(xx, (i % 10) / 10)], -1)


def leftovers(folder) -> list:
    return sorted(p.name for p in folder.iterdir())


def test_mp4_is_h264_with_right_frames_and_size(tmp_path):
    out = tmp_path / "clip.mp4"
    with VideoWriter(out, fps=12) as video:
        for i in range(17):
            video.write(gradient_frame(i, 48, 64))
    info = read_video_info(out)
    assert info == {"frames": 17, "codec": "h264", "width": 64, "height": 48, "fps": 12.0}
    assert leftovers(tmp_path) == ["clip.mp4"]
    # faststart: the moov atom (index) comes before the media data
    data = out.read_bytes()
    assert 0 <= data.find(b"moov") < data.find(b"mdat")
    # pixels survive encoding closely (crf 18)
    reader = imageio_ffmpeg.read_frames(str(out))
    next(reader)
    first = np.frombuffer(next(reader), np.uint8).reshape(48, 64, 3).astype(np.float32) / 255
    reader.close()
    assert np.abs(first - gradient_frame(0, 48, 64)).mean() < 0.03


@pytest.mark.parametrize(("even", "size"), [("pad", (34, 50)), ("crop", (32, 48))])
def test_odd_sizes_are_made_even(tmp_path, even, size):
    out = tmp_path / "odd.mp4"
    with VideoWriter(out, even=even) as video:
        for i in range(3):
            video.write(torch.from_numpy(gradient_frame(i, 33, 49)).permute(2, 0, 1))  # (3, H, W) torch
    info = read_video_info(out)
    assert (info["height"], info["width"]) == size and info["frames"] == 3


@pytest.mark.parametrize("how", ["raise", "sigint"])
def test_keyboard_interrupt_mid_write_leaves_nothing(tmp_path, how):
    out = tmp_path / "interrupted.mp4"
    with pytest.raises(KeyboardInterrupt):
        with VideoWriter(out) as video:
            for i in range(10):
                video.write(gradient_frame(i, 32, 32))
                if i == 4:
                    if how == "sigint":  # a real Ctrl-C: Python's handler raises KeyboardInterrupt
                        signal.raise_signal(signal.SIGINT)
                    raise KeyboardInterrupt
    assert leftovers(tmp_path) == []


def test_exception_keeps_the_previous_video(tmp_path):
    out = tmp_path / "keep.mp4"
    with VideoWriter(out) as video:
        for i in range(4):
            video.write(gradient_frame(i, 32, 32))
    with pytest.raises(ValueError, match="frame 2"):
        with VideoWriter(out) as video:
            for i in range(5):
                video.write(gradient_frame(i, 32, 32 if i < 2 else 30))  # size changes mid-video
    assert leftovers(tmp_path) == ["keep.mp4"] and read_video_info(out)["frames"] == 4


def test_empty_video_and_existing_output_are_refused(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        with VideoWriter(tmp_path / "empty.mp4"):
            pass
    assert leftovers(tmp_path) == []
    (tmp_path / "exists.mp4").write_bytes(b"x")
    with pytest.raises(OutputExistsError, match="exists.mp4"):
        with VideoWriter(tmp_path / "exists.mp4", overwrite=False) as video:
            video.write(gradient_frame(0, 8, 8))
    assert (tmp_path / "exists.mp4").read_bytes() == b"x"


def test_write_outside_context_and_bad_frames():
    with pytest.raises(RuntimeError):
        VideoWriter("never.mp4").write(np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="even"):
        VideoWriter("never.mp4", even="stretch")


def test_contact_sheet_layout_and_png(tmp_path):
    frames = [np.full((10, 20, 3), v, np.float32) for v in (0.0, 0.25, 0.5, 0.75, 1.0)]
    sheet = contact_sheet(frames, cols=3, gap=2, background=1.0)
    assert sheet.shape == (2 * 10 + 2, 3 * 20 + 2 * 2, 3)
    assert sheet[0, 0, 0] == 0.0 and sheet[0, 22, 0] == pytest.approx(0.25, abs=1 / 255)
    assert sheet[12, 0, 0] == pytest.approx(0.75, abs=1 / 255)
    assert np.all(sheet[12:, 44:] == 1.0)  # empty last cell is background
    assert np.all(sheet[10:12] == 1.0)  # gap row
    out = save_contact_sheet(tmp_path / "sheet.png", frames, cols=3)
    back = load_image(out)
    assert back.shape == sheet.shape and np.abs(back - sheet).max() <= 1 / 255 + 1e-6
    assert leftovers(tmp_path) == ["sheet.png"]
    with pytest.raises(ValueError):
        contact_sheet([], cols=2)
