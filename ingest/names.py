"""File names in natural order (``img2`` before ``img10``): how photos, frames and database images
are listed everywhere in ingest."""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["natural_key", "natural_sorted"]


def natural_key(path: Path) -> list:
    """Sort key of ``path``'s name: digit runs as numbers, the rest case-folded."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", path.name)]


def natural_sorted(paths) -> list[Path]:
    """``paths`` in natural order (``img2`` before ``img10``)."""
    return sorted(paths, key=natural_key)
