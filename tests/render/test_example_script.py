"""examples/photos_to_video.py, the README's Python-API path, runs from a photo folder to a video."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_photo_folder_to_video_through_the_public_api(synth_photo_folder, tmp_path):
    video = tmp_path / "fly.mp4"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(REPO / "examples" / "photos_to_video.py"), str(synth_photo_folder),
                           str(video), "--frames", "3", "--size", "64x48"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert video.is_file() and video.stat().st_size > 1000
    assert (tmp_path / "fly_scene" / "scene.json").is_file()
    cameras = json.loads((tmp_path / "fly_cameras.json").read_text())
    assert len(cameras["cameras"]) == 3 and (cameras["width"], cameras["height"]) == (64, 48)
    assert "wrote" in proc.stdout and "3 frames" in proc.stdout
