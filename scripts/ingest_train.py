"""Ingest the real training captures (``../shared/data/train``) into cached Scenes, one capture at a time.

Every capture folder holds only ``images/``; each is posed with the project's own photo ingest
(``ingest.ingest_any`` -> pycolmap SfM, the same path as ``pointweave ingest``) and the Scene is
written OUTSIDE the repository, to ``CACHE/<capture>/`` (default ``/work/cache/train_scenes``).
Photos are never copied into the repository.

Each capture runs in its own child process (multiprocessing, ``spawn``) that calls the ingest API
in-process, so a capture that fails (``PointWeaveError``: its one-line message is recorded), crashes
(a pycolmap abort or segfault) or runs past ``--timeout`` does not stop the others. Captures are
processed smallest first; those whose cached Scene exists are skipped (their cached
``ingest_report.json`` fills the row) unless ``--reingest``. After every capture ``report.json`` and
``report.md`` (a markdown table) under ``--out`` are rewritten atomically, so partial progress
survives an interruption; rerunning the same command resumes.

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 taskset -c 1 .venv/bin/python scripts/ingest_train.py [CAPTURE ...]
        [--data ../shared/data/train] [--cache /work/cache/train_scenes] [--out out/train_ingest]
        [--reingest] [--timeout 5400] [--threads 1]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import shutil
import signal
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

DEFAULT_DATA = REPO.parent / "shared" / "data" / "train"
DEFAULT_CACHE = Path("/work/cache/train_scenes")
DEFAULT_OUT = REPO / "out" / "train_ingest"
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp", ".bmp"}

# Coarse category of each capture (for choosing a validation split of different kinds); the
# README's own "kind" text is recorded beside it.
CATEGORY = {
    "fountain_p11": "facade", "gerrard_hall": "facade", "south_building": "facade",
    "llff_flower": "forward", "bonsai": "indoor", "statue": "outdoor", "cake": "object",
    "kermit": "object", "et_toy": "object", "giza_rooftop": "outdoor", "dorm_room": "indoor",
    "desk_corner": "indoor", "juice_box": "object", "beer_can": "object", "paper_cup": "object",
    "mouse": "object", "coke_can": "object", "otter": "object", "aerial_building": "aerial",
}

# Matching chosen per capture when --matching is auto (measured here, one core):
# south_building's names are a subsampled sequence, so auto picks sequential, and its last 10 photos
# form a second model (90/100 registered, 539 s); exhaustive registers 100/100 (0.31 px, 1240 s).
MATCHING = {"south_building": "exhaustive"}

COLUMNS = ("capture", "category", "kind", "photos", "registered", "cameras", "reproj_px", "points", "matching",
           "seconds", "status", "error")


# ---------------------------------------------------------------------------------------- table
def readme_kinds(data: Path) -> dict[str, str]:
    """``scene -> kind`` from the data README's markdown table (``| scene | kind | photos | origin |``)."""
    kinds: dict[str, str] = {}
    readme = data / "README.md"
    if not readme.is_file():
        return kinds
    for line in readme.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0] not in ("scene", "") and not set(cells[0]) <= set("-: "):
            kinds[cells[0]] = cells[1]
    return kinds


def count_photos(folder: Path) -> int:
    return sum(1 for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
               and not p.name.startswith("."))


def photo_folder(capture: Path) -> Path:
    """The capture's ``images/`` (where the photos are); the capture folder itself if it holds them."""
    images = capture / "images"
    return images if images.is_dir() else capture


def row_from_report(row: dict, report: dict) -> dict:
    row["registered"] = report.get("images_registered")
    err = report.get("mean_reprojection_error_px")
    row["reproj_px"] = None if err is None else round(float(err), 3)
    row["points"] = report.get("num_points")
    row["cameras"] = (report.get("details") or {}).get("num_cameras")
    row["matching"] = (report.get("details") or {}).get("matching")
    row["ingest_seconds"] = report.get("total_seconds")
    row["stage_seconds"] = report.get("stage_seconds")
    row["mapping_attempts"] = (report.get("details") or {}).get("mapping_attempts")
    row["warnings"] = len(report.get("warnings") or [])
    return row


def fmt(value, digits: int = 2) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def write_reports(out: Path, rows: list[dict], meta: dict) -> None:
    from pointweave.atomic import atomic_file

    out.mkdir(parents=True, exist_ok=True)
    with atomic_file(out / "report.json") as tmp:
        tmp.write_text(json.dumps({"meta": meta, "captures": rows}, indent=1))
    done = [r for r in rows if r.get("status") in ("ok", "partial", "cached")]
    lines = [f"# Ingest of the real training captures ({len(done)}/{len(rows)} posed)", "",
             f"Source `{meta['data']}`, Scenes cached in `{meta['cache']}`, updated {meta['updated']}.",
             "`registered < photos` (status `partial`): only the registered photos are in the Scene.", "",
             "| capture | category | kind | photos | registered | reproj. error (px) | points | matching "
             "| seconds | status | error |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        error = (r.get("error") or "").replace("|", "\\|")
        lines.append(f"| {r['capture']} | {r.get('category') or '—'} | {r.get('kind') or '—'} | {fmt(r.get('photos'))} "
                     f"| {fmt(r.get('registered'))} | {fmt(r.get('reproj_px'), 3)} | {fmt(r.get('points'))} "
                     f"| {fmt(r.get('matching'))} | {fmt(r.get('seconds'), 0)} | {r.get('status') or 'pending'} "
                     f"| {error} |")
    with atomic_file(out / "report.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------- child
def _child(source: str, scene_dir: str, tmp_dir: str, options: dict, conn) -> None:
    """Runs in a spawned process: one ``ingest_any`` call; sends ``{"ok": ..., ...}`` back."""
    import tempfile
    import warnings

    def on_term(signum, frame):  # lets atomic_dir / TemporaryDirectory clean up on a timeout
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    os.makedirs(tmp_dir, exist_ok=True)
    tempfile.tempdir = tmp_dir  # pycolmap's work folder goes here (removed by the parent afterwards)
    try:
        from ingest import ingest_any
        from ingest.photos import SfMConfig
        from pointweave.errors import PointWeaveError

        sfm = SfMConfig(max_image_size=options["max_image_size"], matching=options["matching"],
                        num_threads=options["threads"], seed=options["seed"], progress=options["progress"])
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = lambda message, *a, **k: print(f"  warning: {message}", flush=True)
            try:
                # the capture folder as shipped (photos in its images/): detected, as a user's would be
                scene, report = ingest_any(source, scene_dir, sfm=sfm, overwrite=options["overwrite"])
            except PointWeaveError as err:  # IngestError and the rest: the project's one-line messages
                conn.send({"ok": False, "status": "failed", "error": f"{type(err).__name__}: {err}"})
                return
        conn.send({"ok": True, "report": report.to_dict(), "views": len(scene)})
    except BaseException as err:  # noqa: BLE001 - anything else is a bug worth a line in the table
        tb = traceback.format_exc(limit=3)
        print(tb, flush=True)
        first = str(err).splitlines()[0] if str(err) else ""
        try:
            conn.send({"ok": False, "status": "error", "error": f"{type(err).__name__}: {first}"})
        except Exception:
            pass
    finally:
        conn.close()


def run_capture(source: Path, scene_dir: Path, tmp_dir: Path, options: dict, timeout: float) -> dict:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(str(source), str(scene_dir), str(tmp_dir), options, child),
                       name=f"ingest-{scene_dir.name}")
    proc.start()
    child.close()
    result = None
    deadline = time.monotonic() + timeout
    try:
        while result is None and time.monotonic() < deadline:
            if parent.poll(min(5.0, max(0.1, deadline - time.monotonic()))):
                try:
                    result = parent.recv()
                except EOFError:  # the child died without a word
                    break
            elif not proc.is_alive() and not parent.poll(0):
                break
    except KeyboardInterrupt:
        proc.terminate()
        proc.join(30)
        if proc.is_alive():
            proc.kill()
        raise
    if result is None and proc.is_alive():
        proc.terminate()  # SIGTERM -> KeyboardInterrupt in the child: temporary folders are removed
        proc.join(60)
        if proc.is_alive():
            proc.kill()
        proc.join()
        return {"ok": False, "status": "timeout", "error": f"no result after {timeout:.0f} s (killed)"}
    proc.join(60)
    if result is None:
        return {"ok": False, "status": "crashed", "error": f"child process exited with code {proc.exitcode}"}
    return result


def clean_stale(cache: Path, name: str) -> None:
    """Hidden partial folders a killed run of this capture left beside its Scene."""
    for p in cache.glob(f".{name}.partial.*"):
        shutil.rmtree(p, ignore_errors=True)
    for p in cache.glob(f".{name}.old.*"):
        shutil.rmtree(p, ignore_errors=True)


# ---------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("captures", nargs="*", help="capture names (default: every folder of --data)")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="Scene cache (outside the repository)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="report.json / report.md folder")
    parser.add_argument("--reingest", action="store_true", help="ingest again even when the cached Scene exists")
    parser.add_argument("--timeout", type=float, default=5400.0, help="seconds per capture (default 5400)")
    parser.add_argument("--threads", type=int, default=1, help="pycolmap threads (default 1: one core)")
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--matching", default="auto", choices=("auto", "exhaustive", "sequential"),
                        help="auto (default): the ingest's own choice, except the per-capture MATCHING table")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--progress", action="store_true", help="tqdm bars inside each ingest (noisy in a log)")
    args = parser.parse_args(argv)

    data, cache, out = args.data.resolve(), args.cache.resolve(), args.out.resolve()
    if REPO in cache.parents or cache == REPO:
        parser.error(f"--cache {cache} is inside the repository; cache Scenes outside it")
    if not data.is_dir():
        parser.error(f"--data {data}: no such folder")
    available = sorted(p.name for p in data.iterdir() if p.is_dir() and not p.name.startswith("."))
    names = args.captures or available
    unknown = [n for n in names if n not in available]
    if unknown:
        parser.error(f"unknown capture(s) {', '.join(unknown)}; available: {', '.join(available)}")
    kinds = readme_kinds(data)
    photos = {n: count_photos(photo_folder(data / n)) for n in names}
    order = sorted(names, key=lambda n: (photos[n], n))  # small captures first
    cache.mkdir(parents=True, exist_ok=True)

    # Keep rows of captures not in this run (a subset run must not drop earlier results).
    previous: dict[str, dict] = {}
    if (out / "report.json").is_file():
        try:
            previous = {r["capture"]: r for r in json.loads((out / "report.json").read_text())["captures"]}
        except (ValueError, KeyError, TypeError):
            previous = {}
    rows_by_name: dict[str, dict] = dict(previous)
    for n in order:
        rows_by_name[n] = {**{c: None for c in COLUMNS}, **previous.get(n, {}),
                           "capture": n, "category": CATEGORY.get(n), "kind": kinds.get(n), "photos": photos[n]}
        if n not in previous or args.reingest:
            rows_by_name[n]["status"] = "pending"
    all_order = sorted(rows_by_name, key=lambda n: (rows_by_name[n].get("photos") or 0, n))
    meta = {"data": str(data), "cache": str(cache), "options": {k: v for k, v in vars(args).items()
                                                                  if k not in ("captures", "data", "cache", "out")}}

    def save() -> None:
        meta["updated"] = time.strftime("%Y-%m-%d %H:%M:%S")
        write_reports(out, [rows_by_name[n] for n in all_order], meta)

    options = {"max_image_size": args.max_image_size, "matching": args.matching, "threads": args.threads,
               "seed": args.seed, "progress": args.progress, "overwrite": args.reingest}
    print(f"ingest {len(order)} capture(s) from {data} -> {cache} (report: {out})", flush=True)
    save()
    start_all = time.perf_counter()
    for k, name in enumerate(order, 1):
        row = rows_by_name[name]
        scene_dir = cache / name
        prefix = f"[{k}/{len(order)}] {name} ({photos[name]} photos)"
        if (scene_dir / "scene.json").is_file() and not args.reingest:
            report_file = scene_dir / "ingest_report.json"
            if report_file.is_file():
                before = (row.get("registered"), row.get("matching"), row.get("points"))
                row_from_report(row, json.loads(report_file.read_text()))
                if before != (row["registered"], row["matching"], row["points"]) or row.get("seconds") is None:
                    row["seconds"] = row["ingest_seconds"]  # the cached Scene is not the one timed before
                row["status"] = "ok" if row["registered"] == photos[name] else "partial"
            else:
                row["status"] = "cached"
            row["error"] = None
            print(f"{prefix}: cached Scene exists, skipped (--reingest to redo)", flush=True)
            save()
            continue
        clean_stale(cache, name)
        tmp_dir = cache / ".tmp" / name
        matching = MATCHING.get(name, "auto") if args.matching == "auto" else args.matching
        print(f"{prefix}: ingesting ({matching} matching) ...", flush=True)
        t0 = time.perf_counter()
        try:
            result = run_capture(data / name, scene_dir, tmp_dir, {**options, "matching": matching},
                                 args.timeout)
        finally:
            shutil.rmtree(tmp_dir, ignore_errors=True)
        row["seconds"] = round(time.perf_counter() - t0, 1)
        if result["ok"]:
            row_from_report(row, result["report"])
            row["status"] = "ok" if row["registered"] == photos[name] else "partial"
            row["error"] = None
            print(f"{prefix}: {row['status']}: {row['registered']}/{photos[name]} registered, reproj "
                  f"{fmt(row['reproj_px'], 3)} px, {row['points']} points, {row['matching']} matching, "
                  f"{row['seconds']:.0f} s", flush=True)
        else:
            for key in ("registered", "reproj_px", "points", "matching"):
                row[key] = None
            row["status"], row["error"] = result["status"], result["error"]
            print(f"{prefix}: {row['status']} after {row['seconds']:.0f} s: {row['error']}", flush=True)
        save()
    with contextlib.suppress(OSError):  # only when empty: another run on the same cache may be working in it
        (cache / ".tmp").rmdir()
    failed = [n for n in order if rows_by_name[n]["status"] not in ("ok", "partial", "cached")]
    print(f"done in {time.perf_counter() - start_all:.0f} s; {len(order) - len(failed)}/{len(order)} posed"
          + (f"; failed: {', '.join(failed)}" if failed else ""), flush=True)
    print(f"report: {out / 'report.md'}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
