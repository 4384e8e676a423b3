"""scripts/device_check.sh runs end to end: a --device cpu --dry-run prints one JSON with every step."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_device_check_dry_run_on_cpu():
    proc = subprocess.run(["bash", str(REPO / "scripts" / "device_check.sh"), "--device", "cpu", "--dry-run"],
                          capture_output=True, text=True, timeout=600, cwd=str(REPO),
                          env={"PYTHON": sys.executable, "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    lines = proc.stdout.strip().splitlines()
    assert lines, proc.stderr[-2000:]
    report = json.loads(lines[-1])
    assert proc.returncode == 0, report
    assert report["ok"] and report["dry_run"] and report["device"] == "cpu"
    assert report["tests"]["ok"]  # the CUDA-marked tests skip on this machine
    rows = report["bench_model"]["rows"]
    assert {r["K"] for r in rows} == {5, 20} and all(r["render_ms"] > 0 for r in rows)
    assert report["frame_1080p"]["finite"] and report["frame_1080p"]["seconds"] > 0
    assert report["train_burst"]["steps"] == 2 and report["train_burst"]["finite"]


def test_device_check_refuses_cuda_without_a_device():
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "device_check.py"), "--device", "cuda"],
                          capture_output=True, text=True, timeout=120, cwd=str(REPO))
    assert proc.returncode == 2
    assert "cuda" in json.loads(proc.stdout.strip().splitlines()[-1])["error"]
