"""The files a fly-through writes, and the checks that refuse an existing or unwritable output
(and a bad option or camera path file) before any slow stage starts."""

from __future__ import annotations

import os
from pathlib import Path

from pipelines.render.config import TRAJECTORY_KINDS, FlythroughConfig, FlythroughError, check_options
from pipelines.render.path_cameras import read_trajectory_file
from pointweave.atomic import check_output
from pointweave.normalize import Similarity

__all__ = ["check_outputs", "check_request", "output_paths"]


def output_paths(video: str | os.PathLike, output_format: str = "mp4") -> dict[str, Path]:
    """The files a fly-through writes: ``out.mp4`` (or, for ``images``, the folder ``out/`` of PNG
    frames; an ``.mp4`` suffix given with ``images`` is dropped) and its side files beside it."""
    video = Path(video)
    stem = video.with_suffix("") if video.suffix.lower() == ".mp4" or output_format == "mp4" else video
    if output_format == "images":
        video = stem
    return {"video": video, "contact": stem.with_name(stem.name + "_contact.png"),
            "cameras": stem.with_name(stem.name + "_cameras.json"),
            "timings": stem.with_name(stem.name + "_timings.json"),
            "support": stem.with_name(stem.name + "_support.png")}


def check_outputs(paths: list[Path], overwrite: bool) -> None:
    """Refuse existing or unwritable outputs before any work starts."""
    for path in paths:
        check_output(path, overwrite)
        parent = path.parent if str(path.parent) else Path(".")
        existing = parent
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
            raise FlythroughError(f"{path}: cannot write there ({existing} is not a writable folder); "
                                  "choose another -o")


def check_request(output: str | os.PathLike, cfg: FlythroughConfig, with_ply: bool) -> dict[str, Path]:
    """Outputs and the trajectory option checked before any slow stage; returns the output paths."""
    check_options(cfg)
    paths = output_paths(output, cfg.output_format)
    if cfg.output_format == "mp4" and paths["video"].suffix.lower() != ".mp4":
        raise FlythroughError(f"{paths['video']}: the output must be an .mp4 file (or pass --output-format images "
                              "for a folder of PNG frames)")
    to_check = list(paths.values())
    if with_ply and cfg.ply:
        from pointweave.ply import sidecar_paths

        to_check += [Path(cfg.ply), *sidecar_paths(cfg.ply)]
    check_outputs(to_check, cfg.overwrite)
    if cfg.trajectory not in TRAJECTORY_KINDS and Path(cfg.trajectory).suffix.lower() != ".json":
        raise FlythroughError(f"unknown trajectory {cfg.trajectory!r}: use one of {', '.join(TRAJECTORY_KINDS)} "
                              "or a camera_path.json / cameras.json file")
    if cfg.trajectory not in TRAJECTORY_KINDS:  # fail before the slow stages, not after them
        read_trajectory_file(cfg.trajectory, cfg.size, Similarity.identity())
    return paths
