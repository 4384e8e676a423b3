"""Is the fly-through as good as the model? Render a fly-through exactly at held-out photos and compare.

    python benchmarks/flythrough_fidelity.py SCENE [SCENE ...] [-o out/fidelity] [--size WxH] [--modes per-frame fixed]

Each SCENE (a Scene folder, or anything ``pointweave ingest`` takes) is split into *inputs* (the odd
views, 0-based) and *probes* (the even views). A fly-through of the inputs renders a
``pointweave.cameras`` path made of exactly the probe cameras (PNG frames, lossless), and every frame
is scored against its probe photo. The reference is ``pointweave eval`` of the same probes, each from
its 2 nearest inputs (by camera distance), at the same size. Modes: ``per-frame`` (the default
fly-through, ``--transition auto``), ``union`` / ``crossfade`` (``--transition union``: set switches rendered
from both sets' views together; ``crossfade``: the two sets' renders blended) and ``fixed``
(``--fixed-context``: one set for the whole video).

Writes ``fidelity.json`` and ``fidelity.md`` (one row per scene: probes, eval PSNR/SSIM and edge
precision/recall within 2 px, each mode's the same and its PSNR difference to eval) and, per scene and
mode, the fly-through's PNG frames, its ``_contact.png`` and ``_support.png``. The fly-through issue's
bar: per-frame ≥ eval − 0.5 dB.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from pipelines.evaluation.evaluate import EvalConfig, evaluate_scene
from pipelines.evaluation.metrics import edge_scores, psnr, ssim
from pipelines.render.camera_files import save_cameras_json
from pipelines.render.config import FlythroughConfig
from pipelines.render.flythrough import run_flythrough
from pipelines.render.frame_sinks import read_png_frames
from pipelines.render.inputs import working_size
from pipelines.sizes import size_type
from pointweave.normalize import Similarity
from pointweave.scene import SCENE_FILE, Scene
from pointweave.views import fit_image, fit_intrinsics

TRANSITION_OF = {"union": "union", "crossfade": "crossfade"}  # per-frame and fixed: the default ("auto")


def load_scene(source: str, work: Path) -> Scene:
    path = Path(source)
    if (path / SCENE_FILE).is_file():
        return Scene.load(path)
    from ingest import ingest_any
    from ingest.photos import SfMConfig

    scene, _ = ingest_any(path, work / f"{path.name}_scene", sfm=SfMConfig(progress=False), overwrite=True)
    return scene


def subset_scene(scene: Scene, indices: list[int], folder: Path) -> Path:
    """A Scene folder holding only ``indices`` (images hard-linked or copied beside it)."""
    sub = scene.select(indices)
    for view in sub.views:
        src, dst = Path(scene.root) / view.image, folder / view.image
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    Scene(folder, sub.views, dict(scene.provenance)).save(folder)
    return folder


def nearest_inputs(scene: Scene, probe: int, inputs: list[int], k: int = 2) -> list[int]:
    centres = scene.centers()
    dist = np.linalg.norm(centres[inputs] - centres[probe], axis=-1)
    return [inputs[i] for i in np.argsort(dist, kind="stable")[:k]]


def probe_cameras_file(scene: Scene, probes: list[int], size: tuple[int, int], path: Path) -> Path:
    w2c = np.stack([scene.views[i].w2c for i in probes])
    K = np.stack([fit_intrinsics(scene.views[i].K, scene.views[i].height, scene.views[i].width, *size)
                  for i in probes])
    return save_cameras_json(path, w2c, K, size, similarity=Similarity.identity())  # frame "world"


def score_frames(frames: np.ndarray, scene: Scene, probes: list[int],
                 size: tuple[int, int]) -> tuple[list, list, list, list]:
    """PSNR, SSIM, edge precision and edge recall of each frame against its probe photo."""
    pred = torch.from_numpy(frames.astype(np.float32) / 255.0).permute(0, 3, 1, 2)
    gt = torch.stack([torch.from_numpy(fit_image(scene.load_image(i), scene.views[i].K, *size)[0]).permute(2, 0, 1)
                      for i in probes])
    edge_p, edge_r = edge_scores(pred, gt)
    return psnr(pred, gt).tolist(), ssim(pred, gt).tolist(), edge_p.tolist(), edge_r.tolist()


def finite_mean(values: list[float | None]) -> float | None:
    """Mean of the finite values (edge scores are NaN for a frame or photo without edges), None if none."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def measure(source: str, out: Path, size_arg: tuple[int, int] | None, modes: list[str], checkpoint: str | None,
            work: Path) -> dict:
    scene = load_scene(source, work)
    name = Path(source).name
    n = len(scene)
    inputs, probes = list(range(1, n, 2)), list(range(0, n, 2))
    if len(inputs) < 2:
        raise SystemExit(f"{source}: {n} views are too few to split into inputs and probes")
    first = scene.views[inputs[0]]
    size = size_arg or working_size((first.height, first.width))
    row: dict = {"scene": name, "views": n, "inputs": len(inputs), "probes": len(probes), "size": list(size)}

    from pointweave.pretrained import load_model

    model, info = load_model(checkpoint=checkpoint)
    index = {f"{p:04d}": {"context": nearest_inputs(scene, p, inputs), "target": [p]} for p in probes}
    rows = evaluate_scene(model, scene, index, EvalConfig(size=size, methods=("model",), grids=0), name)
    row["eval_psnr"] = float(np.mean([r["psnr"] for r in rows]))
    row["eval_ssim"] = float(np.mean([r["ssim"] for r in rows]))
    row["eval_edge_p"] = finite_mean([r["edge_p"] for r in rows])
    row["eval_edge_r"] = finite_mean([r["edge_r"] for r in rows])
    row["eval_per_probe"] = [r["psnr"] for r in rows]

    inputs_dir = subset_scene(scene, inputs, work / f"{name}_inputs")
    cameras = probe_cameras_file(scene, probes, size, work / f"{name}_probes_cameras.json")
    for mode in modes:
        frames_dir = out / f"{name}_{mode}"
        cfg = FlythroughConfig(trajectory=str(cameras), size=size, output_format="images", overwrite=True,
                               checkpoint=checkpoint, fixed_context=(mode == "fixed"), progress=False,
                               contact_frames=8, transition=TRANSITION_OF.get(mode, "auto"))
        summary = run_flythrough(inputs_dir, frames_dir, cfg)
        p, s, edge_p, edge_r = score_frames(read_png_frames(frames_dir), scene, probes, size)
        row[f"{mode}_psnr"], row[f"{mode}_ssim"] = float(np.mean(p)), float(np.mean(s))
        row[f"{mode}_edge_p"], row[f"{mode}_edge_r"] = finite_mean(edge_p), finite_mean(edge_r)
        row[f"{mode}_minus_eval_db"] = row[f"{mode}_psnr"] - row["eval_psnr"]
        row[f"{mode}_per_probe"] = p
        row[f"{mode}_sets_encoded"] = summary["context"]["sets_encoded"]
        row[f"{mode}_seconds"] = summary["total_s"]
    row["model"] = info.to_dict()
    return row


def scores_cell(r: dict, prefix: str) -> str:
    """``PSNR (SSIM; P edge precision, R edge recall)`` of one column; an edge score is n/a where it is
    undefined (no edges in any frame or photo) or missing (a row written before the edge measure)."""
    edge_p, edge_r = ("n/a" if r.get(f"{prefix}_{k}") is None else f"{r[f'{prefix}_{k}']:.2f}"
                      for k in ("edge_p", "edge_r"))
    return f"{r[f'{prefix}_psnr']:.2f} ({r[f'{prefix}_ssim']:.3f}; P {edge_p}, R {edge_r})"


def table(rows: list[dict], modes: list[str]) -> str:
    """The Markdown table; each score cell is ``PSNR (SSIM; P edge precision, R edge recall)``."""
    head = ("| scene | probes | size | eval (2 nearest) |"
            + "".join(f" fly-through {m} | {m} − eval |" for m in modes))
    lines = [head, "|" + "---|" * (4 + 2 * len(modes))]
    for r in rows:
        cells = [r["scene"], str(r["probes"]), f"{r['size'][1]}x{r['size'][0]}", scores_cell(r, "eval")]
        for m in modes:
            cells += [scores_cell(r, m), f"{r[f'{m}_minus_eval_db']:+.2f} dB"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("-o", "--out", default="out/fidelity")
    ap.add_argument("--size", type=size_type(), default=None, help="WxH (default: the photos' aspect, long side 256)")
    ap.add_argument("--modes", nargs="+", default=["per-frame", "fixed"],
                    choices=["per-frame", "union", "crossfade", "fixed"])
    ap.add_argument("--checkpoint", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="fidelity_") as tmp:
        for source in args.scenes:
            rows.append(measure(source, out, args.size, args.modes, args.checkpoint, Path(tmp)))
            (out / "fidelity.json").write_text(json.dumps(rows, indent=1))
            print(table(rows[-1:], args.modes).splitlines()[-1], flush=True)
    text = table(rows, args.modes)
    (out / "fidelity.md").write_text(text + "\n")
    print(text)
    ok = all(r.get("per-frame_minus_eval_db", 0.0) >= -0.5 for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
