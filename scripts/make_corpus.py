"""Write the bad-input corpus to tests/corpus/ (the tests build the same files in a temp folder).

    .venv/bin/python scripts/make_corpus.py [tests/corpus]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from badinput_corpus import build_corpus, image_corpus  # noqa: E402


def main() -> None:
    import torch

    from pointweave.checkpoint import save_checkpoint
    from pointweave.model import PointWeave
    from synth.scenes import ProceduralConfig, write_scene

    root = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / "tests" / "corpus"
    good = root / "good"
    write_scene(5, good / "scene", ProceduralConfig(size=(32, 32)), num_views=4)
    torch.manual_seed(0)
    model = PointWeave("cpu")
    ckpt = save_checkpoint(good / "untrained.pt", model.state_dict(), "cpu", model.cfg.to_dict())
    from pipelines.cli import main as cli

    cli(["export-ply", str(good / "scene"), "-o", str(good / "points.ply"), "--untrained", "--overwrite"])
    cases = build_corpus(root / "bad", good / "scene", ckpt, good / "points.ply")
    images = image_corpus(root / "images")
    listing = [{"name": c.name, "command": ["pointweave", *c.argv], "must_name": c.names} for c in cases]
    (root / "cases.json").write_text(json.dumps({"cases": listing, "images": [str(p) for p in images]}, indent=1))
    print(f"{len(cases)} CLI cases and {len(images)} image files under {root} (listed in cases.json)")


if __name__ == "__main__":
    main()
