"""`pointweave bench SCENES... -o OUT`: encode/render time, memory and PSNR over K, budgets, sizes, presets."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = ("Measure the speed/accuracy trade (encode and render ms, peak memory, PSNR/SSIM) over K, point budgets, "
        "output sizes and presets; --budget-ms MS picks the most accurate setting that renders within MS.")

DESCRIPTION = HELP + """

The default grid (sizes 128 256 512, K 1 2 5 10 20 40, budgets stride4 stride8 merge merge+conf,
presets cpu paper, 3 repeats, 2 triplets, cost growth) takes about 25 minutes per scene on a 2-core
CPU with one thread: 128² and 256² take about 5, 512² the rest (a paper-preset encode at 512² alone
takes about a minute). --sizes 128 256 is the 5-minute version; --quick takes seconds (64², K 5 20,
cpu only, 1 repeat, 1 triplet). The paper preset has no trained weights: it is timed with random
weights, its PSNR/SSIM are null, and only at stride4/stride8 (the merge budgets' point counts depend
on trained depth). Writes OUT/bench.json, OUT/pareto.png (render ms vs PSNR, the Pareto front
labelled) and OUT/growth.png, and prints the settings table.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipelines.cli.model_args import (
        add_json_argument,
        add_output_argument,
        add_overwrite_argument,
        add_quiet_argument,
        number_in,
        seed_type,
    )
    from pipelines.evaluation.bench import CLOCKS
    from pointweave.model.budget import BUDGET_SETTINGS

    parser.description = DESCRIPTION
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("inputs", nargs="*", metavar="SCENES",
                        help="Scene folders, or dataset folders `pointweave ingest` can import")
    add_output_argument(parser, "output folder: bench.json, pareto.png, growth.png", required=False)
    parser.add_argument("--sizes", type=number_in(int, 16, 8192), nargs="+", default=None, metavar="S",
                        help="square output sizes (default 128 256 512); context views are encoded at that size")
    parser.add_argument("--K", type=number_in(int, 1, 512), nargs="+", default=None, dest="Ks",
                        help="candidate points per ray (default 1 2 5 10 20 40)")
    parser.add_argument("--budgets", nargs="+", default=None, choices=list(BUDGET_SETTINGS),
                        help="point budgets (default: all): stride4 = every point, stride8 = every other per axis "
                             "(M/4), merge = drop cross-view duplicates, merge+conf = also low-confidence points")
    parser.add_argument("--presets", nargs="+", default=None, help="model presets (default cpu paper)")
    parser.add_argument("--decoder-precisions", nargs="+", default=None, choices=("float32", "bfloat16"),
                        dest="precisions", help="decoder precisions to time (default float32; bfloat16 is the speed "
                                                "end on CPUs with AMX/AVX512-BF16 and on GPUs)")
    parser.add_argument("--repeats", type=number_in(int, 1, 10**4), default=None,
                        help="timed renders per setting, median (default 3)")
    parser.add_argument("--triplets", type=number_in(int, 1, 10**4), default=None,
                        help="triplets per scene for PSNR/SSIM (default 2; the first is also timed)")
    parser.add_argument("--gap", type=number_in(int, 1, 1000), default=2,
                        help="triplet context views i and i+gap (default 2)")
    parser.add_argument("--clock", choices=list(CLOCKS), default="wall",
                        help="wall time (default) or process CPU time (steadier on a busy machine; use 1 thread)")
    parser.add_argument("--no-growth", action="store_true", help="skip the cost-growth sweeps")
    parser.add_argument("--quick", action="store_true", help="a seconds-long grid (64², K 5 20, cpu, 1 repeat)")
    parser.add_argument("--budget-ms", type=number_in(float, 0, 1e12, low_open=True), default=None, metavar="MS",
                        help="print the most accurate setting whose render time per frame is <= MS")
    parser.add_argument("--from", dest="from_json", default=None, metavar="BENCH_JSON",
                        help="with --budget-ms: choose from a previous bench.json instead of measuring")
    parser.add_argument("--checkpoint", default=None,
                        help="weights for the preset they were trained for (default: the shipped weights)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    parser.add_argument("--seed", type=seed_type, default=0, help="seed of untrained presets' random weights")
    add_overwrite_argument(parser)
    add_quiet_argument(parser)
    add_json_argument(parser, "bench.json's contents, the files written and, with --budget-ms, the pick")


def _read_json(path: Path) -> dict:
    from pointweave.errors import PointWeaveError

    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise PointWeaveError(f"{path}: cannot read bench results ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("settings"), list):
        raise PointWeaveError(f"{path}: not a `pointweave bench` bench.json (no 'settings' list)")
    return data


def _pick(result: dict, budget_ms: float, as_json: bool = False) -> dict:
    """The pick within ``budget_ms``: printed (a line and a JSON line), or only returned with ``as_json``."""
    from pipelines.evaluation.bench import format_pick, pick_within_budget

    best = pick_within_budget(result, budget_ms)
    if as_json:
        return {"budget_ms": budget_ms, "setting": best}
    print(format_pick(best, budget_ms))
    print(json.dumps({"budget_ms": budget_ms, "setting": best}))
    return {"budget_ms": budget_ms, "setting": best}


def run(args: argparse.Namespace) -> int:
    from pipelines.cli.model_args import cli_warnings
    from pipelines.cli.scenes import check_triplet_views, scene_for
    from pipelines.evaluation.bench import (
        QUICK,
        BenchConfig,
        format_table,
        run_bench,
        write_growth_png,
        write_pareto_png,
    )
    from pointweave.atomic import atomic_dir, check_output
    from pointweave.errors import PointWeaveError

    if args.budget_ms is not None and not args.budget_ms > 0:
        raise PointWeaveError(f"--budget-ms must be > 0, got {args.budget_ms:g}")
    if args.from_json:
        if args.budget_ms is None:
            raise PointWeaveError("--from reads previous results for --budget-ms; pass --budget-ms MS with it")
        pick = _pick(_read_json(Path(args.from_json)), args.budget_ms, as_json=args.json)
        if args.json:
            print(json.dumps(pick))
        return 0
    if not args.inputs:
        raise PointWeaveError("pass at least one scene to measure (or --budget-ms MS --from bench.json)")
    if not args.output:
        raise PointWeaveError("pass -o OUT, the folder for bench.json and the plots")
    out = check_output(args.output, args.overwrite)
    base = QUICK if args.quick else BenchConfig()
    given = {"sizes": args.sizes, "Ks": args.Ks, "budgets": args.budgets, "presets": args.presets,
             "repeats": args.repeats, "triplets": args.triplets, "precisions": args.precisions}
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items() if v is not None}
    if args.quick and args.sizes:  # keep the quick growth sweeps at the chosen size
        kw["growth_size"] = max(args.sizes)
        kw["growth_sizes"] = tuple(sorted(set(args.sizes)))
    from dataclasses import replace

    cfg = replace(base, **kw, gap=args.gap, clock=args.clock, growth=not args.no_growth, device=args.device,
                  checkpoint=args.checkpoint, seed=args.seed, progress=not args.quiet)
    cfg.check()
    scenes = [(Path(p).name, scene_for(Path(p), out.parent / ".pointweave_scenes")) for p in args.inputs]
    for raw, (_, scene) in zip(args.inputs, scenes, strict=True):
        check_triplet_views(raw, scene, args.gap, "bench")
    with cli_warnings("bench"):
        result = run_bench(scenes, cfg)
    with atomic_dir(out, overwrite=args.overwrite) as tmp:
        (tmp / "bench.json").write_text(json.dumps(result, indent=1))
        write_pareto_png(tmp / "pareto.png", result)
        if result["growth"]:
            write_growth_png(tmp / "growth.png", result["growth"])
    written = [out / "bench.json", out / "pareto.png"] + ([out / "growth.png"] if result["growth"] else [])
    if args.json:
        pick = _pick(result, args.budget_ms, as_json=True) if args.budget_ms is not None else None
        print(json.dumps({"outputs": [str(p) for p in written], **result, "pick": pick}, default=str))
        return 0
    print(format_table(result))
    untrained = [p for p, m in result["meta"]["models"].items() if m["untrained"]]
    if untrained:
        print(f"note: {', '.join(untrained)}: no trained weights; timed with random weights, PSNR/SSIM null",
              file=sys.stderr)
    print(f"wrote {out / 'bench.json'}, {out / 'pareto.png'}" + (f", {out / 'growth.png'}" if result["growth"]
                                                                  else "") + f" in {result['meta']['seconds']:.0f} s")
    if args.budget_ms is not None:
        _pick(result, args.budget_ms)
    return 0
