"""SIGTERM at random moments: outputs are complete or absent, temporaries are cleaned up, and
training resumes from its last checkpoint."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipelines.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})


def _kill_after(proc: subprocess.Popen, seconds: float) -> int:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=300)
    return proc.returncode


def _no_temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if "partial" in p.name]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from synth.scenes import ProceduralConfig, write_scene

    root = tmp_path_factory.mktemp("interrupt") / "scene"
    write_scene(4, root, ProceduralConfig(size=(32, 32)), num_views=4)
    return root


@pytest.mark.slow
@pytest.mark.parametrize("delay", sorted(random.Random(7).uniform(2.0, 9.0) for _ in range(2)))
def test_export_ply_is_complete_or_absent(scene, tmp_path, delay):
    from pointweave.ply import load_ply, sidecar_paths

    out = tmp_path / "points.ply"
    code = _kill_after(_start("export-ply", str(scene), "-o", str(out), "--untrained"), delay)
    sidecar, companion = sidecar_paths(out)
    if out.exists():
        assert sidecar.exists() and companion.exists()
        load_ply(out)   # complete: every file reads back
    else:
        assert code != 0
    assert not _no_temporaries(tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("delay", sorted(random.Random(8).uniform(2.0, 9.0) for _ in range(2)))
def test_ingest_is_complete_or_absent(tmp_path, delay):
    from pointweave.scene import Scene
    from synth.scenes import write_photo_folder

    photos = tmp_path / "photos"
    write_photo_folder(0, photos, num_photos=8, size=(120, 160))
    out = tmp_path / "scene"
    code = _kill_after(_start("ingest", str(photos), "-o", str(out)), delay)
    if out.exists():
        assert len(Scene.load(out)) >= 2
    else:
        assert code != 0
    assert not _no_temporaries(tmp_path)


@pytest.mark.slow
def test_training_killed_mid_run_resumes_from_its_checkpoint(tmp_path):
    from pointweave.checkpoint import load_checkpoint

    args = ["train", "-o", str(tmp_path / "run"), "--preset", "cpu", "--size", "32x32", "--batch-size", "2",
            "--workers", "0", "--validate-every", "1000", "--checkpoint-every", "1", "--steps", "50"]
    proc = _start(*args)
    ckpt = tmp_path / "run" / "last.pt"
    deadline = time.monotonic() + 240
    while not ckpt.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    code = _kill_after(proc, 1.0)
    assert code != 0
    step = load_checkpoint(ckpt)["train"]["step"]
    assert 1 <= step < 50
    assert not _no_temporaries(tmp_path)
    done = subprocess.run([sys.executable, "-m", "pipelines.cli", *args[:-1], str(step + 1), "--resume"], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-1500:]
    assert load_checkpoint(ckpt)["train"]["step"] == step + 1


def test_full_disk_gives_one_line_and_no_output(scene, tmp_path, monkeypatch, capsys):
    import errno
    import os

    import numpy as np

    from pipelines.cli import main

    real = np.savez

    def full_disk(file, *args, **kwargs):
        real(file, *args, **kwargs)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(file))

    monkeypatch.setattr(np, "savez", full_disk)
    out = tmp_path / "points.ply"
    assert main(["export-ply", str(scene), "-o", str(out), "--untrained"]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if ": error: " in line]
    assert len(lines) == 1 and "No space left on device" in lines[0] and "Traceback" not in err
    assert not list(tmp_path.glob("points*")) and not _no_temporaries(tmp_path)
