"""What an ingest did: images found / registered / skipped (and why), accuracy, time per stage.

Printed at the end of ``pointweave ingest`` and saved beside the Scene as ``ingest_report.json``.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pointweave.atomic import atomic_file

__all__ = ["IngestReport", "REPORT_FILE"]

REPORT_FILE = "ingest_report.json"


@dataclass
class IngestReport:
    source: str
    format: str
    images_found: int = 0
    images_registered: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)   # {"file", "reason"}
    ignored: list[dict[str, str]] = field(default_factory=list)   # non-image files
    mean_reprojection_error_px: float | None = None
    num_points: int | None = None
    stage_seconds: dict[str, float] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def skip(self, file: str | os.PathLike, reason: str) -> None:
        """Record a skipped input and warn about it (one line naming the file)."""
        self.skipped.append({"file": str(file), "reason": reason})
        self.warn(f"{file}: skipped ({reason})")

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        warnings.warn(message, stacklevel=3)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time a stage; its seconds add up if the stage runs more than once."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.stage_seconds[name] = round(self.stage_seconds.get(name, 0.0) + time.perf_counter() - start, 3)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["total_seconds"] = round(sum(self.stage_seconds.values()), 3)
        return out

    def save(self, folder: str | os.PathLike) -> Path:
        """Write ``ingest_report.json`` into the Scene folder ``folder``, with the Scene's capture gaps."""
        self.note_capture_gaps(folder)
        target = Path(folder) / REPORT_FILE
        with atomic_file(target) as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=1))
        return target

    def note_capture_gaps(self, folder: str | os.PathLike) -> None:
        """``details["capture_gaps"]``: how far apart the photos of the Scene in ``folder`` are
        (:mod:`pointweave.capture_gaps`); nothing when ``folder`` holds no Scene or unreadable points."""
        from pointweave.capture_gaps import capture_gaps
        from pointweave.errors import SceneError
        from pointweave.scene import SCENE_FILE, Scene

        if not (Path(folder) / SCENE_FILE).is_file():
            return  # several Scenes below it (RealEstate10K): each is its own capture
        try:
            gaps = capture_gaps(Scene.load(folder, check_images=False))
        except SceneError:
            return  # advice only: what reads the points for real reports the broken file
        summary = {k: v for k, v in gaps.to_dict().items() if k not in ("nearest_deg", "nearest_index")}
        self.details["capture_gaps"] = summary | {"exceeds": gaps.exceeds}

    def format_text(self) -> str:
        lines = [f"ingest {self.source} ({self.format})",
                 f"  images found       {self.images_found}",
                 f"  registered         {self.images_registered}",
                 f"  skipped            {len(self.skipped)}"]
        lines += [f"    {s['file']}: {s['reason']}" for s in self.skipped]
        if self.ignored:
            lines.append(f"  ignored (not images) {len(self.ignored)}")
        if self.mean_reprojection_error_px is not None:
            lines.append(f"  mean reproj. error {self.mean_reprojection_error_px:.3f} px")
        if self.num_points is not None:
            lines.append(f"  sparse points      {self.num_points}")
        for name, seconds in self.stage_seconds.items():
            lines.append(f"  time {name:<14}{seconds:8.2f} s")
        lines.append(f"  time total        {sum(self.stage_seconds.values()):8.2f} s")
        gaps = self.details.get("capture_gaps") or {}
        if gaps.get("exceeds"):
            lines.append(f"  capture gaps       {gaps['line']}")
        return "\n".join(lines)
