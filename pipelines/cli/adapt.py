"""`pointweave adapt`: fine-tune the model on one scene's own photos within a time budget."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "Adapt the model to one posed scene (leave-one-out fine-tuning for N seconds); writes a checkpoint."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipelines.cli.model_args import (
        add_config_arguments,
        add_json_argument,
        add_model_arguments,
        add_output_argument,
        add_overwrite_argument,
        add_quiet_argument,
    )
    from pipelines.training.adapt import AdaptConfig

    parser.add_argument("scene", help="a Scene folder (or a dataset folder `pointweave ingest` can import)")
    add_output_argument(parser, "the adapted checkpoint (.pt)")
    add_config_arguments(parser, AdaptConfig, ["seconds", "params", "lr", "size"])
    parser.add_argument("--holdout", default="", help="comma-separated view indices never used (for scoring)")
    add_config_arguments(parser, AdaptConfig, ["max_steps"])
    add_overwrite_argument(parser)
    add_quiet_argument(parser)
    add_json_argument(parser, "the checkpoint, its provenance and the final loss; the report is this object "
                      "with or without --json")
    add_model_arguments(parser, point_budget=False, k_min=False)


def run(args: argparse.Namespace) -> int:
    from pipelines.cli.from_config import config_from_args
    from pipelines.cli.scenes import INGEST_MORE, scene_for, too_few_views
    from pipelines.training.adapt import AdaptConfig, adapt
    from pointweave.atomic import check_output
    from pointweave.checkpoint import save_checkpoint
    from pointweave.errors import PointWeaveError
    from pointweave.pretrained import load_model

    out = check_output(args.output, args.overwrite)
    try:
        holdout = [int(v) for v in args.holdout.split(",") if v.strip()]
    except ValueError:
        raise PointWeaveError(f"--holdout must be comma-separated view indices, got {args.holdout!r}") from None
    scene = scene_for(Path(args.scene), out.parent / ".pointweave_scenes")
    keep = len(set(range(len(scene))) - set(holdout))
    need = AdaptConfig().num_context + 1
    if keep < need:  # before the model loads: the job cannot run
        raise too_few_views(args.scene, keep, need, f"adapt ({need - 1} context views and a target, outside "
                            "--holdout)", f"hold out fewer views {INGEST_MORE}")
    model, info = load_model(args.preset, args.checkpoint, device=args.device, allow_untrained=args.untrained,
                             seed=args.seed)
    cfg = config_from_args(AdaptConfig, args, holdout=holdout)  # --seed (the model flags') included
    log = adapt(model, scene, cfg, device=args.device, progress=not args.quiet)
    provenance = {"adapted_on": str(scene.root), "seconds": log[-1]["seconds"] if log else 0.0,
                  "steps": len(log), "params": cfg.params, "holdout": holdout,
                  "base_checkpoint": str(info.checkpoint) if info.checkpoint else None,
                  "base_trained": bool(info.trained)}
    save_checkpoint(out, model.state_dict(), info.preset, model.cfg.to_dict(), provenance=provenance)
    print(json.dumps({"checkpoint": str(out), **provenance,
                      "final_loss": log[-1]["loss"] if log else None}))
    return 0
