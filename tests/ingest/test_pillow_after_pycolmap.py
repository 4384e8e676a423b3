"""Importing ``ingest`` (which loads pycolmap) before Pillow must not break Pillow's PNG writer.

pycolmap's wheel carries its own zlib; loaded first, Pillow's zlib streams were freed by the other
copy and the process aborted on the first PNG saved ("free(): invalid pointer").
"""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = """
import {first}
import numpy as np
from PIL import Image
image = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
Image.fromarray(image).save({path!r})
Image.fromarray(image).save({path!r}, compress_level=9)
assert (np.asarray(Image.open({path!r})) == image).all()
print("saved")
"""


@pytest.mark.parametrize("first", ["ingest", "pointweave.scene_points", "ingest.photos"])
def test_png_writes_after_importing_ingest(tmp_path, first):
    path = str(tmp_path / "out.png")
    proc = subprocess.run([sys.executable, "-c", SCRIPT.format(first=first, path=path)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "saved"
