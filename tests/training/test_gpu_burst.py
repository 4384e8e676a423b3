"""scripts/gpu_burst.sh: the --dry-run runs both phases end to end on this CPU, and bad input fails in one line."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "gpu_burst.sh"


def _burst(*args: str, out: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {"PYTHON": sys.executable, "OMP_NUM_THREADS": "1", "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
           "OUT": str(out), "HOME": os.environ.get("HOME", "/tmp")}
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=str(REPO), env=env)


def _one_line_error(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    return lines[0]


@pytest.mark.slow
def test_dry_run_leaves_a_checkpoint_and_a_table_in_out(tmp_path):
    from pointweave.checkpoint import load_checkpoint
    from pointweave.pretrained import load_model

    out = tmp_path / "out"
    proc = _burst("--device", "cpu", "--dry-run", out=out)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    payload = load_checkpoint(out / "burst.pt", expected_preset="cpu-sparse")
    assert "train" not in payload and payload["provenance"]["stages"][-1]["stopped_at_step"] == 2
    model, _ = load_model(checkpoint=out / "burst.pt")  # the weights fit the preset's network
    assert sum(p.numel() for p in model.parameters()) > 0
    mean = next(r for r in (out / "eval_table.md").read_text().splitlines() if r.startswith("| (mean)"))
    assert math.isfinite(float(mean.split("|")[2].split()[0]))  # gap 2, the burst's PSNR
    report = json.loads((out / "report.json").read_text())
    assert report["ok"] and report["pack"]["bytes"] <= report["pack"]["cap_mb"] * 1e6
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["burst.pt", "burst.log", "eval_table.md", "eval_summary.json", "report.json", "train_log.csv"])
    assert json.loads(proc.stdout.strip().splitlines()[-1].split("] ", 1)[1])["ok"]


@pytest.mark.parametrize("make", ["missing", "empty"])
def test_run_without_a_pack_fails_in_one_line_and_writes_nothing(tmp_path, make):
    pack = tmp_path / "pack"
    if make == "empty":
        pack.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    line = _one_line_error(_burst("run", "--device", "cpu", "--pack", str(pack), out=out, timeout=120))
    assert str(pack) in line and "gpu_burst.sh pack" in line
    assert list(out.iterdir()) == []


def test_pack_refuses_a_held_out_capture_for_training(tmp_path):
    (tmp_path / "scenes").mkdir()
    proc = _burst("pack", "--scenes", str(tmp_path / "scenes"), "--train", "otter", "-o", str(tmp_path / "p"),
                  out=tmp_path, timeout=120)
    line = _one_line_error(proc)
    assert "otter" in line and "held-out" in line and not (tmp_path / "p").exists()


def test_pack_over_its_cap_fails_and_leaves_nothing(tmp_path):
    from synth.scenes import ProceduralConfig, write_scene

    cfg = ProceduralConfig(size=(24, 32), num_context=2, num_target=1, supersample=1)
    for seed, name in ((3, "et_toy"), (4, "otter")):
        write_scene(seed, tmp_path / "scenes" / name, cfg, num_views=4)
    proc = _burst("pack", "--scenes", str(tmp_path / "scenes"), "-o", str(tmp_path / "p"), "--cap-mb", "0.001",
                  out=tmp_path, timeout=120)
    line = _one_line_error(proc)
    assert "cap" in line and str(tmp_path / "p") in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scenes"]  # no pack, no partial folder
