"""What a fly-through tells its user: progress lines, the per-stage timing table, and the summary
JSON written beside the video."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from pointweave.atomic import atomic_file

__all__ = ["capture_gap_line", "finish_summary", "frame_step_summary", "new_stages", "print_summary", "say"]


def say(enabled: bool, message: str) -> None:
    """One progress line on stderr when ``enabled``."""
    if enabled:
        print(message, file=sys.stderr)


def capture_gap_line(scene_folder: str | Path) -> str | None:
    """``capture: ...``, the one line of :meth:`pointweave.capture_gaps.CaptureGaps.describe` for the Scene in
    ``scene_folder`` when a gap between its photos is wider than the model renders well; None otherwise (also
    when the folder holds no Scene yet, or its sparse points are unreadable)."""
    from pointweave.capture_gaps import capture_gaps
    from pointweave.errors import SceneError
    from pointweave.scene import SCENE_FILE, Scene

    if not (Path(scene_folder) / SCENE_FILE).is_file():
        return None
    try:
        gaps = capture_gaps(Scene.load(scene_folder, check_images=False))
    except SceneError:
        return None  # advice only: the encode that reads the points reports the broken file
    return f"capture: {gaps.describe()}" if gaps.exceeds else None


def new_stages() -> dict[str, float]:
    """The stage clock of a job: seconds per stage, filled in as the stages run."""
    return {"ingest": 0.0, "load_model": 0.0, "encode": 0.0, "trajectory": 0.0, "render": 0.0, "video": 0.0}


def print_summary(summary: dict, stream=sys.stderr) -> None:
    """The stage table (seconds, per-frame figures) and the context/support lines of a summary."""
    frames = summary["frames"]
    per_frame = {"render": "ms/frame", "video": "ms/frame"}
    print(f"{'stage':<12} {'seconds':>9}", file=stream)
    for name, sec in summary["stages_s"].items():
        note = f"{1000 * sec / frames:.1f} {per_frame[name]}" if name in per_frame else ""
        print(f"{name:<12} {sec:>9.2f}  {note}", file=stream)
    print(f"{'total':<12} {summary['total_s']:>9.2f}  {frames / summary['total_s']:.2f} frames/s overall",
          file=stream)
    if summary.get("estimate"):
        spent = summary["stages_s"]["render"] + summary["stages_s"]["encode"]
        print(f"estimated {summary['estimate']['estimate_s']:.0f} s for encode + render beforehand, took {spent:.0f} s",
              file=stream)
    ctx = summary.get("context")
    if ctx:
        print(f"context: {ctx['mode']}, {ctx['views_per_set']} views per set, {ctx['sets_encoded']} sets encoded, "
              f"{ctx['cache_hits']} cache hits, {ctx['blended_frames']} {ctx.get('transition', 'crossfade')} frames "
              "round a switch", file=stream)
    support = summary.get("support")
    if support:
        print(f"support: p95 {support['p95_distance_spacings']:.2f} capture spacings from the nearest photo, "
              f"{support['p95_angle_deg']:.1f} deg from its view", file=stream)


def frame_step_summary(steps: list[float], plan) -> dict:
    """Largest consecutive-frame change (mean absolute difference, [0, 1]) at the frames where the
    heaviest context set changes versus everywhere else: a switch that pops shows as the larger."""
    switches = set(plan.switches())
    at = [s for i, s in enumerate(steps, start=1) if i in switches]
    rest = [s for i, s in enumerate(steps, start=1) if i not in switches]
    return {"switch_frames": sorted(switches), "max_at_switch": max(at) if at else None,
            "max_elsewhere": max(rest) if rest else None, "mean": float(np.mean(steps)) if steps else None,
            "per_frame": [round(s, 5) for s in steps]}


def finish_summary(summary: dict, stages: dict[str, float], t_start: float, timings_path: Path,
                   progress: bool) -> dict:
    """Add totals and per-frame figures, write the summary JSON atomically, print the table."""
    total = time.perf_counter() - t_start
    stages["other"] = max(0.0, total - sum(v for k, v in stages.items() if k != "other"))
    num = summary["frames"]
    summary.update({"stages_s": stages, "total_s": total, "render_ms_per_frame": 1000.0 * stages["render"] / num,
                    "video_ms_per_frame": 1000.0 * stages["video"] / num,
                    "encode_and_render_ms_per_frame": 1000.0 * (stages["render"] + stages["encode"]) / num})
    with atomic_file(timings_path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=str))
    if progress:
        print_summary(summary)
    return summary
