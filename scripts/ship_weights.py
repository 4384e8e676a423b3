#!/usr/bin/env python3
"""Turn a training checkpoint into the shipped weights: model only (no optimizer), with provenance.

The trainer's ``last.pt`` carries the optimizer, scheduler and RNG state for ``--resume`` (3x the
size of the weights). The shipped file keeps the model state, its preset and config, and a
provenance record: for every stage given, the run folder's exact command line (from its
``train_config.json``) and the step the stage stopped at, so the README's "how these weights were
made" can be rerun as written.

    .venv/bin/python scripts/ship_weights.py runs/cpu64 runs/cpu128 -o pointweave/weights/cpu.pt
    .venv/bin/python scripts/ship_weights.py runs/real1 --previous pointweave/weights/cpu.pt -o new.pt --data "..."
"""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

from pointweave.checkpoint import load_checkpoint, save_checkpoint


def stage_record(run: Path) -> dict:
    """The command and final step of one training run folder."""
    ck = load_checkpoint(run / "last.pt")
    config = json.loads((run / "train_config.json").read_text())
    argv = config.get("argv") or []
    command = " ".join(shlex.quote(a) for a in ["pointweave", *argv[1:]]) if argv else None
    train = config.get("train", {})
    return {"run": run.name, "command": command, "stopped_at_step": int(ck.get("train", {}).get("step", -1)),
            "planned_steps": train.get("steps"), "image_size": train.get("image_size"),
            "batch_size": train.get("batch_size"), "num_targets": train.get("num_targets")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="training run folders in stage order (last = weights)")
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--note", default="", help="free text stored in the provenance")
    parser.add_argument("--previous", type=Path, default=None,
                        help="shipped weights the first run started from: their stages come first (their run "
                             "folders need not exist any more)")
    parser.add_argument("--data", default="procedural only (synth/scenes.py); no real photo set",
                        help="what the stages trained on")
    args = parser.parse_args()
    final = load_checkpoint(args.runs[-1] / "last.pt")
    earlier = load_checkpoint(args.previous).get("provenance", {}) if args.previous else {}
    stages = list(earlier.get("stages", [])) + [stage_record(run) for run in args.runs]
    data = args.data if not earlier else f"{earlier.get('data', '')}; then {args.data}"
    provenance = {"stages": stages, "data": data, "note": args.note}
    # the point budget is an inference choice, not a property of the weights: left out, it resolves to
    # the preset's default (presets.POINT_BUDGETS) when the weights load
    model_config = {k: v for k, v in final["model_config"].items() if k != "point_budget"}
    save_checkpoint(args.out, final["model"], final["preset"], model_config, provenance=provenance)
    size_mb = args.out.stat().st_size / 2**20
    print(json.dumps({"out": str(args.out), "size_mb": round(size_mb, 2), **provenance}, indent=1))


if __name__ == "__main__":
    main()
