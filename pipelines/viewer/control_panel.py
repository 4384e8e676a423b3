"""The viewer page's controls: the widgets, section by section, and what each one does.

Sections, top to bottom: the status line; *Live render* (readout, support overlay, K, point budget,
widths, context views); *Scene* (frusta, featured points, Gaussian splats); *Camera path* (keyframes,
FOV, timing, video size, scrub, save / load / upload, Render); *Renders* (download buttons). Each
callback runs through the app's guard, so a bad value becomes one line in the page and the terminal.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from pipelines.render.support import MAX_ANGLE_DEG, MAX_SPACINGS
from pointweave.errors import PointWeaveError

from .render_state import w2c_from_camera

__all__ = ["FULL_WIDTHS", "PREVIEW_WIDTHS", "ControlPanel"]

PREVIEW_WIDTHS = ("64", "80", "96", "128")
FULL_WIDTHS = ("128", "192", "256", "384", "512")
NO_KEYFRAMES = "no keyframes yet: move to a view and press *Add keyframe*"


def _with(options: tuple[str, ...], value: int) -> tuple[str, ...]:
    """Dropdown options including ``value`` (a width given on the command line), in numeric order."""
    return tuple(sorted({*options, str(int(value))}, key=int))


class ControlPanel:
    """The GUI widgets of ``app``'s page (built on construction, in page order) and their callbacks.

    ``app`` is the :class:`~pipelines.viewer.app.ViewerApp` (not imported here: it imports this module).
    """

    def __init__(self, app):
        self.app = app
        gui, src = app.server.gui, app.source
        self.status = gui.add_markdown(f"{src.kind} **{src.path.name}**: {len(src.names)} views, "
                                       f"{len(src.cloud_xyz)} featured points "
                                       f"({'trained' if src.info.trained else 'UNTRAINED'} {src.info.preset} model)")
        with gui.add_folder("Live render"):
            self._build_live_render(gui)
        with gui.add_folder("Scene"):
            self._build_scene(gui)
        with gui.add_folder("Camera path"):
            self._build_camera_path(gui)
        self.downloads = gui.add_folder("Renders")
        self._wire_live_render()
        self._wire_scene()
        self._wire_camera_path()

    # ------------------------------------------------------------------ Live render
    def _build_live_render(self, gui) -> None:
        settings, src = self.app.settings, self.app.source
        self.readout = gui.add_markdown("waiting for the browser's camera")
        self.support_text = gui.add_markdown("")
        self.overlay = gui.add_checkbox("Support overlay", initial_value=False,
                                        hint=f"tint the view red beyond {MAX_SPACINGS:g} capture spacings or "
                                             f"{MAX_ANGLE_DEG:g} deg from the nearest photo")
        self.K = gui.add_slider("K (candidates per ray)", min=1, max=40, step=1, initial_value=int(settings.K or 20))
        from pointweave.model.budget import BUDGET_SETTINGS

        budgets = ("preset", *BUDGET_SETTINGS)
        self.budget = gui.add_dropdown("Point budget", budgets,
                                       initial_value=settings.point_budget
                                       if settings.point_budget in budgets else "preset",
                                       disabled=src.kind != "scene")
        self.full_width = gui.add_dropdown("Render width", _with(FULL_WIDTHS, settings.full_width),
                                           initial_value=str(settings.full_width))
        self.preview_width = gui.add_dropdown("Preview width", _with(PREVIEW_WIDTHS, settings.preview_width),
                                              initial_value=str(settings.preview_width))
        self.views = gui.add_slider("Context views per frame", min=1, max=max(2, min(8, len(src.names))), step=1,
                                    initial_value=settings.views, disabled=src.kind != "scene")

    def _wire_live_render(self) -> None:
        g, state = self.app.guard, self.app.state
        self.overlay.on_update(g(lambda _: state.set("support_overlay", self.overlay.value)))
        self.K.on_update(g(lambda _: state.set("K", int(self.K.value))))
        self.budget.on_update(g(lambda _: self._budget()))
        self.full_width.on_update(g(lambda _: state.set("full_width", int(self.full_width.value))))
        self.preview_width.on_update(g(lambda _: state.set("preview_width", int(self.preview_width.value))))
        self.views.on_update(g(lambda _: self._views()))

    def _budget(self) -> None:
        name = None if self.budget.value == "preset" else self.budget.value
        self.app.live.set_point_budget(name)
        self.app.info(f"point budget {self.budget.value}: context sets are encoded again as they are needed")
        self.app.state.rerender()

    def _views(self) -> None:
        self.app.live.set_views(int(self.views.value))
        self.app.state.rerender()

    # ------------------------------------------------------------------ Scene
    def _build_scene(self, gui) -> None:
        src = self.app.source
        self.show_frusta = gui.add_checkbox("Photos (frusta)", initial_value=True)
        self.show_points = gui.add_checkbox("Featured points", initial_value=True)
        # off by default: under software WebGL (a browser without a GPU) viser's splat shader washes the page out
        self.show_splats = gui.add_checkbox("Gaussian splats", initial_value=False,
                                            hint="the encoded points as 3D Gaussians (as `pointweave export-splat` "
                                                 "writes them; needs a browser with GPU WebGL)")
        self.points_shown = gui.add_slider("Points shown", min=1000, max=max(2000, min(500_000, len(src.cloud_xyz))),
                                           step=1000, initial_value=min(self.app.options.points_shown,
                                                                        max(2000, len(src.cloud_xyz))))

    def _wire_scene(self) -> None:
        g, app = self.app.guard, self.app
        self.show_frusta.on_update(g(lambda _: [setattr(f, "visible", self.show_frusta.value) for f in app.frusta]))
        self.show_points.on_update(g(lambda _: setattr(app.cloud, "visible", self.show_points.value)))
        self.points_shown.on_update(g(lambda _: self._points_budget()))
        self.show_splats.on_update(g(lambda _: self._splats_visible()))

    def _splats_visible(self) -> None:
        if self.app.splats is not None:
            self.app.splats.visible = bool(self.show_splats.value)

    def _points_budget(self) -> None:
        visible = self.show_points.value
        self.app.show_points(int(self.points_shown.value))
        self.app.cloud.visible = visible

    # ------------------------------------------------------------------ Camera path
    def _build_camera_path(self, gui) -> None:
        app = self.app
        self.key_list = gui.add_markdown(NO_KEYFRAMES)
        self.add_key = gui.add_button("Add keyframe (current view)")
        self.key_number = gui.add_number("Keyframe #", initial_value=1, min=1, step=1)
        with gui.add_folder("Edit keyframe", expand_by_default=False):
            self.goto_key = gui.add_button("Go to keyframe")
            self.key_earlier = gui.add_button("Move earlier")
            self.key_later = gui.add_button("Move later")
            self.remove_key = gui.add_button("Remove keyframe")
            self.set_key_fov = gui.add_button("Set its FOV to the FOV below")
            self.clear_keys = gui.add_button("Clear all keyframes")
        self.fov = gui.add_number("FOV (deg, view and new keyframes)", initial_value=float(
            np.degrees(app.source.capture_fov[0])), min=1.0, max=179.0, step=0.5)
        self.seconds = gui.add_number("Duration (s)", initial_value=app.path.seconds, min=0.1, step=0.1)
        self.fps = gui.add_number("FPS", initial_value=app.path.fps, min=1, max=240, step=1)
        self.loop = gui.add_checkbox("Loop", initial_value=False)
        H, W = app.path.size
        self.size = gui.add_text("Video size (WxH)", initial_value=f"{W}x{H}")
        self.scrub = gui.add_slider("Scrub", min=0.0, max=1.0, step=0.001, initial_value=0.0)
        self.file_name = gui.add_text("File name", initial_value="camera_path.json")
        self.save = gui.add_button("Save camera_path.json")
        self.load_from = gui.add_text("Load from (path)", initial_value="", disabled=not app.local)
        self.load = gui.add_button("Load")
        self.upload = gui.add_upload_button("Upload camera_path.json", mime_type="application/json")
        self.render = gui.add_button("Render fly-through", color="green")
        self.progress = gui.add_progress_bar(0.0, visible=False)
        self.render_text = gui.add_markdown("")

    def _wire_camera_path(self) -> None:
        g, app = self.app.guard, self.app
        self.add_key.on_click(g(self._add_key))
        self.goto_key.on_click(g(self._goto_key))
        self.key_earlier.on_click(g(lambda _: self._move_key(-1)))
        self.key_later.on_click(g(lambda _: self._move_key(1)))
        self.remove_key.on_click(g(self._remove_key))
        self.set_key_fov.on_click(g(self._set_key_fov))
        self.clear_keys.on_click(g(lambda _: (app.path.clear(), app.draw_path())))
        self.seconds.on_update(g(lambda _: (app.path.set_timing(seconds=float(self.seconds.value)), app.draw_path())))
        self.fps.on_update(g(lambda _: (app.path.set_timing(fps=float(self.fps.value)), app.draw_path())))
        self.loop.on_update(g(lambda _: (setattr(app.path, "loop", bool(self.loop.value)), app.draw_path())))
        self.size.on_update(g(lambda _: self._video_size()))
        self.fov.on_update(g(lambda _: self._fov_to_cameras()))
        self.scrub.on_update(g(self._scrub))
        self.save.on_click(g(self._save))
        self.load.on_click(g(lambda _: self._load(self.load_from.value)))
        self.upload.on_upload(g(self._upload))
        self.render.on_click(g(lambda _: app.start_render()))

    def show_keyframes(self) -> None:
        """The keyframe list line, after the path changed."""
        path = self.app.path
        rows = [f"{i + 1}: FOV {k.fov:.0f}°" for i, k in enumerate(path.keyframes)]
        self.key_list.content = ("**keyframes:** " + ", ".join(rows) + f" — {path.num_frames} frames") \
            if rows else NO_KEYFRAMES

    def show_timing(self) -> None:
        """Duration, FPS, loop and video size from the path (after one was loaded)."""
        path = self.app.path
        self.seconds.value, self.fps.value, self.loop.value = path.seconds, path.fps, path.loop
        self.size.value = f"{path.size[1]}x{path.size[0]}"

    def _selected(self) -> int:
        keys = self.app.path.keyframes
        i = int(self.key_number.value) - 1
        if not 0 <= i < len(keys):
            raise IndexError(f"no keyframe #{i + 1}: the path has {len(keys)}")
        return i

    def _add_key(self, event) -> None:
        camera = event.client.camera
        w2c = w2c_from_camera(camera.wxyz, camera.position)
        fov = float(np.degrees(camera.fov)) if camera.fov else float(self.fov.value)
        index = self.app.path.add(w2c, fov=fov, aspect=float(camera.aspect) if camera.image_height else None)
        self.key_number.value = index + 1
        self.app.draw_path()

    def _goto_key(self, event) -> None:
        key = self.app.path.keyframes[self._selected()]
        self.app.move_camera(event.client, key.w2c, key.fov)

    def _move_key(self, offset: int) -> None:
        self.key_number.value = self.app.path.move(self._selected(), offset) + 1
        self.app.draw_path()

    def _remove_key(self, _) -> None:
        self.app.path.remove(self._selected())
        self.key_number.value = max(1, min(int(self.key_number.value), len(self.app.path.keyframes)))
        self.app.draw_path()

    def _set_key_fov(self, _) -> None:
        self.app.path.set_fov(self._selected(), float(self.fov.value))
        self.app.draw_path()

    def _fov_to_cameras(self) -> None:
        """The FOV box sets every tab's camera FOV (so the live view shows it and new keyframes take it)."""
        fov = float(np.radians(float(self.fov.value)))
        for client in self.app.server.get_clients().values():
            client.camera.fov = fov

    def _video_size(self) -> None:
        from pipelines.sizes import parse_size

        self.app.path.size = parse_size(self.size.value)
        self.app.draw_path()

    def _scrub(self, event) -> None:
        if not self.app.path.keyframes or event.client is None:
            return
        w2c, fov = self.app.path.at(float(self.scrub.value))
        self.app.move_camera(event.client, w2c, fov)

    def _save(self, event) -> None:
        out = self.app.save_path(self.file_name.value)
        if event.client is not None:
            event.client.send_file_download(out.name, out.read_bytes())

    def _load(self, text: str) -> None:
        if not self.app.local:
            raise ValueError("loading by path is for a local server only; upload the file instead")
        self.app.load_path(text)

    def _upload(self, _) -> None:
        upload = self.upload.value
        with tempfile.TemporaryDirectory() as tmp:
            name = Path(upload.name or "camera_path.json").name
            path = Path(tmp) / name
            path.write_bytes(upload.content)
            try:
                self.app.load_path(path)
            except PointWeaveError as err:
                raise ValueError(str(err).replace(str(path), name)) from None

    # ------------------------------------------------------------------ Renders
    def add_download(self, outputs: dict[str, Path]) -> None:
        """A *Download* button for a finished render (its video, contact sheet and cameras)."""
        with self.downloads:
            button = self.app.server.gui.add_button(f"Download {outputs['video'].name}", icon=None)
        files = [outputs["video"], outputs["contact"], outputs["cameras"]]

        @button.on_click
        def _(event) -> None:
            if event.client is not None:
                for f in files:
                    if f.is_file():
                        event.client.send_file_download(f.name, f.read_bytes())
