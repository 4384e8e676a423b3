"""Turn weights of one preset into weights of a larger preset that render exactly the same.

Two ways a preset grows, both starting as an identity until training moves them:
- a deeper decoder (``cpu`` -> ``cpu-deep``): NAFNet blocks are residual with zero-initialised scales
  (β = γ = 0), so a block added to a level changes nothing;
- the sparse-depth input (``cpu`` -> ``cpu-sparse``): its two convolutions are zero-initialised, so the
  SfM points add nothing to the regressor features and depth logits.
Every tensor of the source checkpoint is copied; the new ones keep their fresh initialisation. The
validity ramp of the source is kept. Used by issue #17's capacity and sparse-depth studies:

    .venv/bin/python scripts/grow_preset.py pointweave/weights/cpu.pt --preset cpu-deep -o runs/cpu_deep_init.pt
    .venv/bin/python scripts/grow_preset.py pointweave/weights/cpu.pt --preset cpu-sparse -o runs/cpu_sparse_init.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch

from pointweave.checkpoint import load_checkpoint, save_checkpoint
from pointweave.config import ModelConfig
from pointweave.errors import PointWeaveError
from pointweave.model import PointWeave
from pointweave.presets import get_preset


def grow(source: str | Path, preset: str, seed: int = 0) -> tuple[PointWeave, ModelConfig, list[str]]:
    """The ``preset`` model holding ``source``'s weights; returns it, its config and the new tensors' names."""
    payload = load_checkpoint(source)
    src_cfg = ModelConfig.from_dict(payload["model_config"])
    cfg = get_preset(preset)
    cfg = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder,
                                                             validity_ramp=src_cfg.decoder.validity_ramp))
    torch.manual_seed(seed)
    model = PointWeave(cfg)
    fix = f"grow only into a preset with the widths of {payload['preset']!r} and at least its depth and inputs"
    try:
        result = model.load_state_dict(payload["model"], strict=False)
    except RuntimeError as exc:  # a size mismatch: another width
        raise PointWeaveError(f"{source}: its tensors do not fit {preset!r} ({str(exc).splitlines()[1].strip()}); "
                              f"{fix}") from None
    if result.unexpected_keys:
        raise PointWeaveError(f"{source}: {preset!r} has no place for {result.unexpected_keys[0]} (and "
                              f"{len(result.unexpected_keys) - 1} more); {fix}")
    state = model.state_dict()
    for key in result.missing_keys:
        if key.endswith((".beta", ".gamma")) and state[key].abs().max() != 0:
            raise PointWeaveError(f"{key}: a new block's residual scale is not zero, the grown model would differ")
        if key.startswith("backbone.sparse_") and state[key].abs().max() != 0:
            raise PointWeaveError(f"{key}: a new sparse-depth convolution is not zero, the grown model would differ")
    return model, cfg, list(result.missing_keys)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="a checkpoint (e.g. pointweave/weights/cpu.pt)")
    p.add_argument("--preset", default="cpu-deep")
    p.add_argument("-o", "--out", required=True)
    args = p.parse_args(argv)
    try:
        model, cfg, new = grow(args.source, args.preset)
    except PointWeaveError as exc:
        print(f"grow_preset: {exc}", file=sys.stderr)
        return 2
    save_checkpoint(args.out, model.state_dict(), cfg.name, cfg.to_dict(),
                    provenance={"grown_from": str(args.source), "new_tensors": len(new)})
    print(f"{args.out}: {cfg.name}, {len(new)} new tensors (identity blocks), "
          f"{sum(t.numel() for t in model.parameters()) / 1e6:.2f} M parameters")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
