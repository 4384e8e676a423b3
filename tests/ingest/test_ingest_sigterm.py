"""SIGTERM at any moment of `pointweave ingest` (while the commands are imported, during SfM, while
the Scene is written, during the interpreter's teardown): exit 130 with one line, or 0 with the
complete Scene; never -15, never glog's native stack trace, never a partial folder."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ENV = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}


def _ingest(photos: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipelines.cli", "ingest", str(photos), "-o", str(out), "--quiet"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)


@pytest.mark.slow
def test_sigterm_at_any_stage_is_one_line_or_a_complete_scene(synth_photo_folder, tmp_path):
    from pointweave.scene import Scene

    start = time.monotonic()
    proc = _ingest(synth_photo_folder, tmp_path / "full")
    proc.communicate(timeout=600)
    total = time.monotonic() - start
    assert proc.returncode == 0
    for k, fraction in enumerate((0.05, 0.3, 0.6, 0.85, 1.1)):
        out = tmp_path / f"scene{k}"
        proc = _ingest(synth_photo_folder, out)
        time.sleep(total * fraction)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
        # -2: Python ended itself with SIGINT after the one line (a KeyboardInterrupt in the teardown of a
        # start-up cut short); a shell reports it as 130 like the rest
        assert proc.returncode in (0, 130, -2), (fraction, proc.returncode, err[-500:])
        assert "***" not in err and "Traceback" not in err  # glog's "*** SIGTERM received" / Python's
        if proc.returncode != 0:
            assert not out.exists()
            assert len([ln for ln in err.splitlines() if "interrupted" in ln]) == 1
        else:
            assert len(Scene.load(out)) >= 2
        assert not [p for p in tmp_path.glob(".*") if "partial" in p.name]
