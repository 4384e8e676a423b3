"""Write the bad-input corpus to tests/corpus/ (the tests build the same files in a temp folder).

    .venv/bin/python scripts/make_corpus.py [tests/corpus]
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _corpus_module():
    """``tests/badinput_corpus.py``, the cases the tests build too (loaded by file: tests/ is no package)."""
    spec = importlib.util.spec_from_file_location("badinput_corpus", REPO / "tests" / "badinput_corpus.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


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
    corpus = _corpus_module()
    cases = corpus.build_corpus(root / "bad", good / "scene", ckpt, good / "points.ply")
    images = corpus.image_corpus(root / "images")
    listing = [{"name": c.name, "command": ["pointweave", *c.argv], "must_name": c.names} for c in cases]
    (root / "cases.json").write_text(json.dumps({"cases": listing, "images": [str(p) for p in images]}, indent=1))
    print(f"{len(cases)} CLI cases and {len(images)} image files under {root} (listed in cases.json)")


if __name__ == "__main__":
    main()
