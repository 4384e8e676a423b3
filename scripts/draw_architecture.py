"""Draw docs/architecture.svg: the packages, the pipelines rooms, and the one-way data flow.

    .venv/bin/python scripts/draw_architecture.py [docs/architecture.svg]

Plain SVG written by hand (no plotting library is installed, and a diagram of boxes and arrows needs
none); the text in the boxes is the room's job, kept in step with docs/architecture.md.
"""

from __future__ import annotations

import sys
from html import escape
from pathlib import Path

from pointweave.atomic import atomic_file

WIDTH, HEIGHT = 1180, 640
LINE = 17  # px per text line

# (x, y, w, title, lines, fill)
BOXES = {
    "inputs": (20, 60, 170, "your inputs", ["photo folders", "videos", "COLMAP, LLFF, DTU,", "transforms.json,",
                                             "Middlebury, RE10K"], "#f4f4f4"),
    "ingest": (230, 40, 200, "ingest/", ["real inputs -> Scene", "photos.py: pycolmap SfM", "video.py: sharp frames",
                                         "formats/: the importers", "select.py: context views",
                                         "nearfar.py, undistort.py"], "#dbeafe"),
    "synth": (230, 300, 200, "synth/", ["procedural scenes -> Scene", "scenes.py: samples, writers",
                                        "raycast.py, cameras.py", "textures.py, photometric.py"], "#fde68a"),
    "scene": (455, 160, 180, "Scene", ["pointweave/scene.py", "scene.json + images/", "OpenCV w2c, K (px)",
                                        "near/far per view"],
              "#ffffff"),
    "pointweave": (660, 40, 230, "pointweave/", ["the model + camera geometry", "encode: views -> PointSet",
                                                 "render: project, knn,", "attention, retrieval,",
                                                 "cues, decode", "ModelConfig (what it is)",
                                                 "RenderOptions (how it runs)", "ply, checkpoint, pretrained"],
                   "#dcfce7"),
    "cli": (930, 20, 230, "pipelines/cli/", ["argument parsing only:", "one module per command,",
                                             "calls the rooms below"], "#ede9fe"),
    "render": (930, 140, 230, "pipelines/render/", ["flythrough.py: the job", "inputs, path_cameras,",
                                                    "frame_context, frame_loop,", "frame_sinks, video, report",
                                                    "trajectories, auto_path, support"], "#fee2e2"),
    "training": (930, 300, 230, "pipelines/training/", ["train.py: the loop (DDP)", "data, data_mix, real_split",
                                                        "losses, adapt"], "#fee2e2"),
    "evaluation": (930, 420, 230, "pipelines/evaluation/", ["evaluate: the paper's protocol", "baselines, metrics",
                                                            "sweeps, bench, plots"], "#fee2e2"),
    "viewer": (930, 540, 230, "pipelines/viewer/", ["pointweave view (viser)"], "#fee2e2"),
}

ARROWS = [("inputs", "ingest", ""), ("ingest", "scene", ""), ("synth", "scene", ""), ("scene", "pointweave", ""),
          ("pointweave", "render", ""), ("pointweave", "training", ""),
          ("pointweave", "evaluation", ""), ("pointweave", "viewer", ""), ("synth", "training", "training data")]


def _height(lines: list[str]) -> int:
    return 34 + LINE * len(lines)


def _box(x, y, w, title, lines, fill) -> str:
    h = _height(lines)
    out = [f'<rect x="{x}" y="{y}" width="{w}" height="{h}" rx="8" fill="{fill}" stroke="#333" stroke-width="1.5"/>',
           f'<text x="{x + 10}" y="{y + 22}" font-weight="bold" font-size="15">{escape(title)}</text>']
    out += [f'<text x="{x + 10}" y="{y + 42 + LINE * i}" font-size="13">{escape(t)}</text>'
            for i, t in enumerate(lines)]
    return "\n".join(out)


def _anchor(name: str, towards: tuple[float, float]) -> tuple[float, float]:
    """The point on the box's left or right edge (or bottom/top) facing ``towards``."""
    x, y, w, _, lines, _ = BOXES[name]
    h = _height(lines)
    cx, cy = x + w / 2, y + h / 2
    if abs(towards[0] - cx) > w / 2:
        return (x + w if towards[0] > cx else x), min(max(towards[1], y + 10), y + h - 10)
    return cx, (y + h if towards[1] > cy else y)


def _centre(name: str) -> tuple[float, float]:
    x, y, w, _, lines, _ = BOXES[name]
    return x + w / 2, y + _height(lines) / 2


def _arrow(a: str, b: str, label: str) -> str:
    x1, y1 = _anchor(a, _centre(b))
    x2, y2 = _anchor(b, _centre(a))
    out = f'<line x1="{x1:.0f}" y1="{y1:.0f}" x2="{x2:.0f}" y2="{y2:.0f}" stroke="#333" stroke-width="1.6" ' \
          'marker-end="url(#head)"/>'
    if label:
        out += f'\n<text x="{(x1 + x2) / 2:.0f}" y="{(y1 + y2) / 2 - 6:.0f}" font-size="12" fill="#555" ' \
               f'text-anchor="middle">{escape(label)}</text>'
    return out


def svg() -> str:
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" '
             f'viewBox="0 0 {WIDTH} {HEIGHT}" font-family="DejaVu Sans, Arial, sans-serif">',
             '<defs><marker id="head" markerWidth="10" markerHeight="8" refX="9" refY="4" orient="auto">'
             '<path d="M0,0 L10,4 L0,8 z" fill="#333"/></marker></defs>',
             f'<rect width="{WIDTH}" height="{HEIGHT}" fill="white"/>',
             '<text x="20" y="620" font-size="13" fill="#555">Data flows along the arrows. Imports: pointweave '
             'imports no other package, ingest and synth import only pointweave, pipelines may import all three '
             '(tests/architecture/test_layering.py).</text>']
    parts += [_arrow(*a) for a in ARROWS]
    parts += [_box(*b) for b in BOXES.values()]
    x, y, w, _, lines, _ = BOXES["cli"]
    parts.append(f'<line x1="{x + w / 2}" y1="{y + _height(lines)}" x2="{x + w / 2}" y2="140" stroke="#7c3aed" '
                 'stroke-width="1.6" stroke-dasharray="5,3" marker-end="url(#head)"/>')
    parts.append("</svg>")
    return "\n".join(parts) + "\n"


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "docs" / "architecture.svg"
    with atomic_file(out, overwrite=True) as tmp:
        tmp.write_text(svg())
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
