"""Screenshot `pointweave view` in headless Chromium, and time page load -> first refined render.

    python scripts/viewer_screenshot.py ../shared/data/middlebury_templeRing -o docs/viewer_temple.jpg

Loads the input as `pointweave view` does, serves it on a free local port, opens it in headless Chromium
(``--window-size``), waits for the first full-resolution render of the opening camera, prints a JSON line
(times, the opening camera's support, the sizes rendered) and saves the page as a JPEG (quality lowered
until it is under ``--max-kb``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipelines.viewer.headless import DevTools, free_port, wait_for

# WebGL through ANGLE on SwiftShader (software); POINTWEAVE_GL_FLAGS overrides, e.g. "--disable-gpu"
GL_FLAGS = os.environ.get("POINTWEAVE_GL_FLAGS", "--use-angle=swiftshader --enable-unsafe-swiftshader").split()


def save_jpeg(image: np.ndarray, path: Path, max_kb: float) -> int:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    for quality in range(90, 30, -5):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok and len(buf) <= max_kb * 1024:
            break
    path.write_bytes(buf.tobytes())
    return quality


def splat_shot(app, tab, cid: int, args) -> dict:
    """The splat layer on its own: the tab's live render stopped and its background cleared, the photos'
    frusta and the featured points hidden, the camera pulled back along its view; saved to ``--splat-output``."""
    app.panel.show_splats.value = True
    app.panel.show_frusta.value = False  # the photos on the frusta would stand in front of the layer
    app.panel.show_points.value = False
    app.loops[cid].stop(timeout=5)
    client = app.server.get_clients()[cid]
    client.scene.set_background_image(np.full((8, 8, 3), 24, np.uint8), format="png")
    start = app.start
    forward = np.asarray(start.look_at, float) - np.asarray(start.position, float)
    with client.atomic():
        client.camera.position = tuple(np.asarray(start.position, float) - args.pull_back * forward)
        client.camera.look_at = tuple(float(x) for x in start.look_at)
    time.sleep(3.0)  # the page draws the splats at the new camera
    shot = tab.screenshot()
    quality = save_jpeg(shot, Path(args.splat_output), args.max_kb)
    return {"output": args.splat_output, "jpeg_quality": quality, "pull_back": args.pull_back,
            "mean_brightness": round(float(shot.mean()), 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("input", help="photos, a dataset or a Scene folder, or a featured PLY")
    parser.add_argument("-o", "--output", default=None, help="the JPEG (default: none, timing only)")
    parser.add_argument("--window", default="1280,800", help="browser window W,H (default 1280,800)")
    parser.add_argument("--render-width", type=int, default=256)
    parser.add_argument("--preview-width", type=int, default=80)
    parser.add_argument("--no-splats", action="store_true", help="the splat layer off in the screenshot")
    parser.add_argument("--splat-output", default=None,
                        help="also a JPEG of the splat layer itself: the live render stopped, the camera pulled back "
                             "from the opening view by --pull-back look distances")
    parser.add_argument("--pull-back", type=float, default=0.6)
    parser.add_argument("--no-points", action="store_true", help="the featured points off in the screenshot")
    parser.add_argument("--scene-dir", default=None, help="where the input is ingested (default: a temp folder)")
    parser.add_argument("--max-kb", type=float, default=150.0)
    parser.add_argument("--untrained", action="store_true")
    parser.add_argument("--timeout", type=float, default=300.0)
    args = parser.parse_args(argv)

    from pipelines.render.config import FlythroughConfig
    from pipelines.viewer.app import ViewerApp, ViewerOptions
    from pipelines.viewer.source import load_source

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        print("chromium is not installed", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="viewer_screenshot_"))
    t0 = time.perf_counter()
    src = load_source(args.input, FlythroughConfig(untrained=args.untrained, progress=False),
                      Path(args.scene_dir) if args.scene_dir else tmp / "scene")
    load_s = time.perf_counter() - t0
    t_app = time.perf_counter()
    app = ViewerApp(src, ViewerOptions(port=free_port(), output_dir=tmp / "out", preview_width=args.preview_width,
                                       full_width=args.render_width, quiet=True))
    app.panel.show_splats.value = not args.no_splats
    if args.no_points:
        app.panel.show_points.value = False
    devtools_port = free_port()
    proc = subprocess.Popen([chromium, "--headless", "--no-sandbox", *GL_FLAGS, "--disable-background-networking",
                             "--disable-component-update", "--disable-sync", "--no-first-run",
                             f"--user-data-dir={tmp / 'profile'}",
                             f"--remote-debugging-port={devtools_port}", f"--window-size={args.window}",
                             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tab = None
    try:
        tab = DevTools(devtools_port)
        app.warmed.wait(args.timeout)  # the opening view's set, encoded while `pointweave view` prints its URL
        warm_s = time.perf_counter() - t_app
        t_nav = time.perf_counter()
        tab.call("Page.navigate", url=app.url)
        wait_for(lambda: len(app.loops) > 0, args.timeout, "a client")
        t_client = time.perf_counter()
        cid = next(iter(app.loops))
        wait_for(lambda: "preview" in app.last.get(cid, {}), args.timeout, "the first preview")
        t_preview = time.perf_counter()
        wait_for(lambda: "full" in app.last.get(cid, {}), args.timeout, "the first refined render")
        t_full = time.perf_counter()
        state = app.last[cid]
        latest = state["latest"]
        time.sleep(1.5)  # the page draws the last background image and the splats
        wait_for(lambda: tab.js("document.body.innerText.includes(\"photos' support\")"), 20, "the support line")
        text = tab.js("document.body.innerText") or ""
        support_line = next((line for line in text.splitlines() if "capture spacings" in line), "")
        shot = tab.screenshot()
        report = {"input": args.input, "load_s": round(load_s, 1), "views": len(src.names),
                  "server_start_to_opening_view_encoded_s": round(warm_s, 2),
                  "page_load_to_client_s": round(t_client - t_nav, 2),
                  "page_load_to_first_preview_s": round(t_preview - t_nav, 2),
                  "page_load_to_first_refined_s": round(t_full - t_nav, 2),
                  "preview": state.get("preview"), "full": state.get("full"),
                  "support": latest.support.text(src.names) if latest.support else None,
                  "support_line_in_page": support_line, "window": args.window,
                  "splats": len(app.splat_arrays[0]) if app.splat_arrays is not None else 0}
        if args.output:
            quality = save_jpeg(shot, Path(args.output), args.max_kb)
            report.update(output=args.output, jpeg_quality=quality, kb=round(Path(args.output).stat().st_size / 1024))
        if args.splat_output:
            report["splat_shot"] = splat_shot(app, tab, cid, args)
        print(json.dumps(report))
    finally:
        if tab is not None:
            tab.close()
        proc.terminate()
        proc.wait(10)
        app.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
