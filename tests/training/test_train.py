"""The trainer: exact resume, DDP equals one process on the combined batch, safe checkpoints."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pointweave.checkpoint import load_checkpoint
from pointweave.errors import CheckpointError

REPO = Path(__file__).resolve().parents[2]
TINY = ["--preset", "cpu", "--size", "32x32", "--batch-size", "2", "--workers", "0", "--validate-every", "1000",
        "--log-every", "1", "--warmup", "2", "--perceptual-weight", "0.05"]


def _train(out: Path, steps: int, *extra: str) -> None:
    from pipelines.cli import main

    assert main(["train", "-o", str(out), "--steps", str(steps), *TINY, *extra]) == 0


def _losses(out: Path) -> list[float]:
    import csv

    with (out / "train_log.csv").open() as fh:
        return [float(row["loss"]) for row in csv.DictReader(fh)]


@pytest.mark.slow
def test_resume_continues_with_identical_losses(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    _train(straight, 4, "--checkpoint-every", "100")
    _train(split, 2, "--checkpoint-every", "100")   # stops at step 2 with last.pt, as after a kill
    _train(split, 4, "--checkpoint-every", "100", "--resume")
    assert _losses(split) == pytest.approx(_losses(straight), rel=1e-5, abs=1e-7)
    a = load_checkpoint(straight / "last.pt")["model"]
    b = load_checkpoint(split / "last.pt")["model"]
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    assert load_checkpoint(split / "last.pt")["train"]["step"] == 4


def test_existing_run_needs_resume_and_missing_run_cannot_resume(tmp_path, capsys):
    from pipelines.cli import main

    assert main(["train", "-o", str(tmp_path / "none"), "--steps", "1", "--resume", *TINY]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(REPO / "pyproject.toml", run / "last.pt")  # any file where a checkpoint would be
    assert main(["train", "-o", str(run), "--steps", "1", *TINY]) == 2
    assert "pass --resume" in capsys.readouterr().err


def test_resume_refuses_a_pickled_checkpoint(tmp_path, capsys):
    from pipelines.cli import main

    run = tmp_path / "run"
    run.mkdir()
    torch.save({"format": "pointweave.checkpoint", "version": 1, "preset": "cpu", "model_config": {},
                "model": {}, "train": {"step": 1, "hook": os.system}}, run / "last.pt")
    assert main(["train", "-o", str(run), "--steps", "2", "--resume", *TINY]) == 2
    err = capsys.readouterr().err
    assert "refused" in err and "last.pt" in err and "Traceback" not in err
    with pytest.raises(CheckpointError):
        load_checkpoint(run / "last.pt")


@pytest.mark.slow
def test_torchrun_two_processes_match_one_process_on_the_combined_batch(tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.exists():
        pytest.skip("torchrun is not installed beside this Python")
    # Depth supervision is a masked mean over valid pixels, which does not split evenly across
    # ranks; the image losses (L1 and SSIM means) do, so equality is checked with those.
    args = ["train", "--steps", "3", *TINY, "--depth-weight", "0", "--checkpoint-every", "100"]
    # the ranks run one thread each; the reference must too (two threads round the reductions differently:
    # the 99th percentile below came out 1.07e-5 with the suite run from a shell without OMP_NUM_THREADS)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _train(tmp_path / "single", 3, "--depth-weight", "0", "--checkpoint-every", "100")
    finally:
        torch.set_num_threads(threads)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run([str(torchrun), "--nproc_per_node", "2", "--master_port", "29517", "-m", "pipelines.cli",
                             *args, "-o", str(tmp_path / "ddp")], cwd=REPO, env=env, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    a = load_checkpoint(tmp_path / "single" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "ddp" / "last.pt")["model"]
    assert a.keys() == b.keys()
    diffs = torch.cat([(a[k] - b[k]).abs().flatten() for k in a if a[k].is_floating_point()])
    # Gradients agree to float rounding (~1e-6 relative); AdamW's normalization turns rounding on
    # near-zero gradients into steps of up to the learning rate, so a few parameters differ by
    # O(lr) while the rest match to rounding.
    assert float(diffs.max()) < 2e-3, f"DDP and single-process parameters differ by {float(diffs.max())}"
    assert float(torch.quantile(diffs, 0.99)) < 1e-5
    assert int((diffs > 1e-5).sum()) < 0.01 * diffs.numel()
    init = load_checkpoint(tmp_path / "single" / "last.pt")["train"]["step"]
    assert init == 3
