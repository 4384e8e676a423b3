"""The viser server of ``pointweave view``: its lifecycle and the wiring between the scene, the controls
and the renders.

The page has three parts: the 3D scene (capture frusta with photos, the featured points, Gaussian splats,
the camera path), built here; the controls (:mod:`pipelines.viewer.control_panel`); and what each tab
renders now (:mod:`pipelines.viewer.render_state`). Everything shared (scene, controls, path, renders)
lives at server level, so a reloaded or second tab sees the same state; each tab has its own camera and
its own :class:`~pipelines.viewer.progressive.ProgressiveLoop`. Renders run on a server thread: closing the
tab neither stops them nor loses their video, which stays listed (with a download button) for every tab
that connects later. The HTTP side serves viser's own page only; the renders reach the page over its
websocket.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pointweave.errors import PointWeaveError
from pointweave.poses import world_up

from .control_panel import ControlPanel
from .live import LiveRenderer, LiveSettings, RenderResult
from .path_editor import PathModel
from .render_state import RenderState, pose_of, start_camera
from .source import ViewerSource, splat_arrays, subsample

__all__ = ["LOCAL_HOSTS", "ViewerApp", "ViewerOptions", "serve_notice"]

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
FRUSTUM_SPACINGS = 0.25  # depth of a photo's frustum, in capture spacings
NEAR_SPACINGS = 0.3  # the page's near plane: a frustum the camera sits in is clipped, not drawn over the render


@dataclass
class ViewerOptions:
    """Server options (``pointweave view``'s flags)."""

    host: str = "127.0.0.1"
    """Interface to listen on; loopback by default (viser's own default listens on every interface)."""
    port: int = 8080
    """TCP port; 0, or a port that is taken, lets the system pick a free one."""
    output_dir: Path = Path("out/view")
    """Where saved camera paths and rendered fly-throughs go."""
    preview_width: int = 80
    """Width (pixels) of the first, coarse render while the camera moves."""
    full_width: int = 256
    """Width (pixels) the render is refined to once the camera stops."""
    points_shown: int = 30_000
    """Featured points (and splats) drawn in the 3D scene."""
    settle_s: float = 0.25
    """Seconds the camera must stay still before the refinement starts."""
    quiet: bool = False
    """No progress messages on the terminal (errors are still printed)."""


def serve_notice(host: str, port: int) -> str | None:
    """The one-line notice for a server reachable from other machines (None when it is local)."""
    if host in LOCAL_HOSTS:
        return None
    return (f"pointweave view: listening on {host}:{port}: anyone who can reach this machine there can view the "
            "scene and start renders (the default, 127.0.0.1, is this machine only)")


def _point_size(xyz: np.ndarray, spacing: float) -> float:
    """The median distance between neighbouring points (so the cloud reads as a surface, not as blobs)."""
    if len(xyz) < 2:
        return 0.02 * spacing
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xyz).query(xyz, k=2)
    size = 0.35 * float(np.median(d[:, 1]))
    return size if np.isfinite(size) and size > 0 else 0.02 * spacing


def _one_line(err: BaseException) -> str:
    text = (str(err).splitlines() or [""])[0]
    return text if isinstance(err, PointWeaveError | ValueError | IndexError) else f"{type(err).__name__}: {text}"


class _NoHandshakeNoise(logging.Filter):
    """Browsers open spare connections and close them unused; websockets logs each with a traceback."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.getMessage() != "opening handshake failed"


def _quiet_handshake_errors() -> None:
    logger = logging.getLogger("websockets.server")
    if not any(isinstance(f, _NoHandshakeNoise) for f in logger.filters):
        logger.addFilter(_NoHandshakeNoise())


class ViewerApp:
    """``pointweave view``'s server (see the module docstring). ``close()`` stops it.

    Attributes:
        source: the scene or PLY being viewed, with its model.
        live, settings: the renderer every tab shares and its settings.
        state: what each tab renders now (:class:`~pipelines.viewer.render_state.RenderState`).
        panel: the controls (:class:`~pipelines.viewer.control_panel.ControlPanel`).
        path: the camera path being edited.
        renders: the finished fly-throughs (``video``, ``outputs``, ``summary``).
        errors: every error line shown so far.
    """

    def __init__(self, source: ViewerSource, options: ViewerOptions | None = None):
        import viser

        self.source = source
        self.options = options or ViewerOptions()
        self.output_dir = Path(self.options.output_dir)
        n = len(source.names)
        views = min(2, n) if source.kind == "scene" else n
        self.settings = LiveSettings(K=source.model.cfg.knn_k, views=views,
                                     point_budget=source.cfg.point_budget,
                                     full_width=self.options.full_width, preview_width=self.options.preview_width)
        self.live = LiveRenderer(source.model, source.scene, source.similarity, source.encode_size,
                                 source.capture_w2c, source.names, source.depth, source.cache,
                                 preset_points=source.preset_points, fixed_points=source.fixed_points,
                                 device=source.cfg.device, settings=self.settings, options=source.info.options)
        self.state = RenderState(self.live, self.settings, self.options.settle_s,
                                 on_error=lambda message: self.error(message),
                                 on_report=lambda text, result: self._show_readout(text, result))
        H, W = source.encode_size
        self.path = PathModel(size=(H, W))
        self.renders: list[dict] = []
        self.render_thread: threading.Thread | None = None
        self.errors: list[str] = []
        self._draw_lock = threading.RLock()
        self._stopping = False

        _quiet_handshake_errors()
        with contextlib.redirect_stdout(io.StringIO()):  # viser's own banner: `pointweave view` prints the URL
            self.server = viser.ViserServer(host=self.options.host, port=self.options.port, label="PointWeave",
                                            verbose=False)
        self.port = self.server.get_port()
        # no public share tunnel from the page: the server is shared only by --host, knowingly
        self.server.gui.configure_theme(show_share_button=False)
        self.server.request_share_url = lambda *a, **k: None
        self._build_scene()
        self.panel = ControlPanel(self)
        self.draw_path()
        self.server.on_client_connect(self.state.connect)
        self.server.on_client_disconnect(self.state.disconnect)
        # the opening view's context set is encoded now, while the user opens the page, not after
        self.warmed = threading.Event()
        threading.Thread(target=self._warm, name="pointweave-view-warm", daemon=True).start()

    def _warm(self) -> None:
        try:
            self.live.warm(self.start.index)
        except Exception as err:  # noqa: BLE001 - the first render meets (and reports) the same error
            self.say(f"could not encode the opening view ahead: {_one_line(err)}")
        finally:
            self.warmed.set()

    # ------------------------------------------------------------------ info
    @property
    def local(self) -> bool:
        """Whether the server listens on this machine only (loading by path is allowed then)."""
        return self.options.host in LOCAL_HOSTS

    @property
    def loops(self) -> dict:
        """Each tab's progressive loop (:attr:`RenderState.loops`)."""
        return self.state.loops

    @property
    def last(self) -> dict:
        """Each tab's latest renders (:attr:`RenderState.last`)."""
        return self.state.last

    @property
    def url(self) -> str:
        host = self.options.host
        shown = "localhost" if host in ("127.0.0.1", "localhost") else ("[::1]" if host == "::1" else host)
        return f"http://{shown}:{self.port}/"

    def say(self, message: str) -> None:
        if not self.options.quiet:
            print(f"pointweave view: {message}", file=sys.stderr, flush=True)

    def error(self, message: str) -> None:
        """Bad input: one line in the page and in the terminal."""
        self.errors.append(message)
        print(f"pointweave view: error: {message}", file=sys.stderr, flush=True)
        self.panel.status.content = f"**error:** {message}"

    def info(self, message: str) -> None:
        self.panel.status.content = message
        self.say(message)

    def guard(self, fn: Callable) -> Callable:
        """A GUI callback whose failures become one line (page and terminal), never a dead server."""

        def wrapped(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except (PointWeaveError, ValueError, IndexError, OSError) as err:
                self.error(_one_line(err))
            except Exception as err:  # noqa: BLE001 - a bug in one callback must not stop the server
                self.error(_one_line(err))
                traceback.print_exc()

        return wrapped

    def _show_readout(self, text: str, result: RenderResult) -> None:
        self.panel.readout.content = text
        if result.support is not None:
            self.panel.support_text.content = result.support.text(self.source.names)

    # ------------------------------------------------------------------ scene
    def _build_scene(self) -> None:
        src, scene = self.source, self.server.scene
        w2c = src.capture_w2c.numpy()
        up = world_up(src.capture_w2c)
        scene.set_up_direction(tuple(float(x) for x in up))
        spacing = max(self.live.capture.spacing, 1e-6)
        self.frusta = []
        for i, (M, fov, aspect, thumb) in enumerate(zip(w2c, src.capture_fov, src.capture_aspect, src.thumbs,
                                                        strict=True)):
            wxyz, pos = pose_of(M)
            self.frusta.append(scene.add_camera_frustum(f"/capture/{i:03d}_{src.names[i]}", fov=float(fov),
                                                        aspect=float(aspect), scale=FRUSTUM_SPACINGS * spacing,
                                                        thickness=1.5, thickness_units="screen", image=thumb,
                                                        wxyz=wxyz,
                                                        position=pos, color=(40, 40, 40)))
        self.cloud = None
        self.show_points(self.options.points_shown)
        self.curve = None
        self.key_frusta: list = []
        # the browser opens at a photo (the one nearest the middle of the capture), looking along its axis at
        # the scene's depth, with its FOV; the near plane (just beyond the frusta's depth) clips the frustum
        # of the photo the camera sits at, which would hide the render
        self.start = start_camera(w2c, src.capture_fov, max(src.depth, 2 * NEAR_SPACINGS * spacing))
        cam = self.server.initial_camera
        cam.position = tuple(float(x) for x in self.start.position)
        cam.look_at = tuple(float(x) for x in self.start.look_at)
        cam.up = tuple(float(x) for x in self.start.up)
        cam.fov = self.start.fov
        cam.near = NEAR_SPACINGS * spacing
        cam.far = 1000.0 * max(src.depth, spacing)
        self.state.start = self.start
        self.splats = None
        self.splat_arrays = None
        self.show_splats(self.options.points_shown)

    def show_splats(self, budget: int) -> None:
        """The encoded points as Gaussian splats (:func:`~pipelines.viewer.source.splat_arrays`), a layer
        beside the point cloud, in the viewer's frame like everything else in the scene."""
        points = self.source.point_set()
        if points is None:
            return
        stride = getattr(getattr(self.source.model, "cfg", None), "stride", None)
        self.splat_arrays = splat_arrays(points, int(budget), stride=stride)
        centers, covariances, rgbs, opacities = self.splat_arrays
        if self.splats is not None:
            self.splats.remove()
            self.splats = None
        if len(centers):
            self.splats = self.server.scene.add_gaussian_splats("/splats", centers=centers, covariances=covariances,
                                                                rgbs=rgbs, opacities=opacities)
            self.splats.visible = bool(getattr(self, "panel", None) is not None and self.panel.show_splats.value)

    def show_points(self, budget: int) -> None:
        xyz, rgb = subsample(self.source.cloud_xyz, self.source.cloud_rgb, int(budget))
        if self.cloud is not None:
            self.cloud.remove()
        self.cloud = self.server.scene.add_point_cloud("/points", points=xyz.astype(np.float32),
                                                       colors=(np.clip(rgb, 0, 1) * 255).astype(np.uint8),
                                                       point_size=_point_size(xyz, self.live.capture.spacing),
                                                       point_shape="rounded")
        self.points_visible = True

    def draw_path(self) -> None:
        # viser runs each GUI callback on its own thread: two redraws at once would update handles the
        # other one has just removed, so the path is redrawn by one thread at a time
        with self._draw_lock:
            self._draw_path_locked()

    def _draw_path_locked(self) -> None:
        scene = self.server.scene
        for h in self.key_frusta:
            h.remove()
        self.key_frusta = []
        if self.curve is not None:
            self.curve.remove()
            self.curve = None
        spacing = max(self.live.capture.spacing, 1e-6)
        for i, key in enumerate(self.path.keyframes):
            wxyz, pos = pose_of(key.w2c)
            self.key_frusta.append(scene.add_camera_frustum(f"/path/key_{i:03d}", fov=float(np.radians(key.fov)),
                                                            aspect=float(key.aspect),
                                                            scale=0.75 * FRUSTUM_SPACINGS * spacing,
                                                            thickness=2.0, thickness_units="screen", wxyz=wxyz,
                                                            position=pos,
                                                            color=(240, 140, 20)))
        if len(self.path.keyframes) >= 2:
            pts = self.path.curve(200)
            segs = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
            self.curve = scene.add_line_segments("/path/curve", points=segs, colors=(240, 140, 20),
                                                 thickness=3.0, thickness_units="screen")
        self.panel.show_keyframes()

    # ------------------------------------------------------------------ camera path
    def add_keyframe(self, w2c: np.ndarray, fov_deg: float | None = None) -> int:
        """Programmatic twin of *Add keyframe* (scripts and tests)."""
        index = self.path.add(w2c, fov=fov_deg)
        self.draw_path()
        return index

    def move_camera(self, client, w2c: np.ndarray, fov_deg: float | None = None) -> None:
        """Put a tab's camera at ``w2c`` (the live render follows)."""
        wxyz, pos = pose_of(np.asarray(w2c, dtype=np.float64))
        with client.atomic():
            client.camera.wxyz = wxyz
            client.camera.position = pos
            if fov_deg:
                client.camera.fov = float(np.radians(fov_deg))

    def _path_file(self, name: str) -> Path:
        name = (name or "camera_path.json").strip()
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,100}", name):
            raise ValueError(f"file name {name!r}: use letters, digits, '.', '_' or '-' (it is saved in "
                             f"{self.output_dir})")
        return self.output_dir / (name if name.lower().endswith(".json") else name + ".json")

    def save_path(self, name: str = "camera_path.json") -> Path:
        """Write the path as ``camera_path.json`` (nerfstudio) in the input world, under the output folder."""
        self.path.set_timing(seconds=float(self.panel.seconds.value), fps=float(self.panel.fps.value))
        out = self.path.save(self._path_file(name), similarity=self.source.similarity)
        self.info(f"saved {out} ({len(self.path.keyframes)} keyframes, {self.path.num_frames} frames at "
                  f"{self.path.fps:g} fps)")
        return out

    def load_path(self, path: str | Path) -> None:
        if not str(path).strip():
            raise ValueError("type the path of a camera_path.json to load (or upload one)")
        self.path = PathModel.load(Path(str(path).strip()).expanduser(), similarity=self.source.similarity)
        self.panel.show_timing()
        self.draw_path()
        note = f" (note: {self.path.notes[0]})" if self.path.notes else ""
        self.info(f"loaded {path}: {len(self.path.keyframes)} keyframes, {self.path.seconds:g} s at "
                  f"{self.path.fps:g} fps{note}")

    # ------------------------------------------------------------------ Render
    def start_render(self, name: str | None = None) -> threading.Thread:
        """Save the path and render it with the fly-through on a server thread (one at a time)."""
        if self.render_thread is not None and self.render_thread.is_alive():
            raise ValueError("a render is already running; wait for it to finish")
        stamp = time.strftime("%Y%m%d-%H%M%S")
        name = name or f"render-{stamp}"
        path_file = self.save_path(f"{name}_camera_path.json")
        video = self.output_dir / f"{name}.mp4"
        src, cfg = self.source, self.source.cfg
        views = int(self.settings.views)

        def on_frame(done: int, total: int) -> None:
            if self._stopping:  # the server is closing: the fly-through removes its partial files
                raise KeyboardInterrupt("the viewer was stopped")
            self.panel.progress.value = 100.0 * done / total
            self.panel.render_text.content = f"rendering {video.name}: frame {done}/{total}"

        run_cfg = replace(cfg, trajectory=str(path_file), size=None, K=self.settings.K, progress=False,
                          overwrite=False, output_format="mp4", ply=None,
                          point_budget=self.settings.point_budget, encode_size=src.encode_size,
                          context=views if views >= 2 else None, fixed_context=False, scene_dir=None)

        def job() -> None:
            from pipelines.render.flythrough import run_flythrough, run_render

            t0 = time.perf_counter()
            try:
                if src.kind == "ply":
                    summary = run_render(src.path, video, run_cfg, on_frame=on_frame)
                else:
                    summary = run_flythrough(src.path, video, run_cfg, on_frame=on_frame)
            except KeyboardInterrupt:
                self.panel.render_text.content = "render abandoned (the viewer was stopped)"
                return
            except Exception as err:  # noqa: BLE001 - reported as one line; the server carries on
                self.panel.progress.visible = False
                self.panel.render_text.content = f"**render failed:** {_one_line(err)}"
                self.error(f"render failed: {_one_line(err)}")
                if not isinstance(err, PointWeaveError):
                    traceback.print_exc()
                return
            outputs = {k: Path(v) for k, v in summary["outputs"].items()}
            self.renders.append({"video": outputs["video"], "outputs": outputs, "summary": summary})
            self.panel.progress.value = 100.0
            self.panel.render_text.content = (f"done in {time.perf_counter() - t0:.0f} s: **{outputs['video']}** "
                                        f"({summary['frames']} frames at {summary['fps']:g} fps, "
                                        f"{summary['video_size'][1]}x{summary['video_size'][0]})")
            self.say(f"rendered {outputs['video']}")
            self.panel.add_download(outputs)

        self.panel.progress.value = 0.0
        self.panel.progress.visible = True
        self.panel.render_text.content = f"rendering {video.name} from {path_file.name} ..."
        self.say(f"rendering {video} ({self.path.num_frames} frames)")
        self.render_thread = threading.Thread(target=job, name="pointweave-view-flythrough", daemon=True)
        self.render_thread.start()
        return self.render_thread

    # ------------------------------------------------------------------ life
    def close(self, render_timeout: float = 60.0) -> None:
        """Stop the server; a render in progress stops at its next frame and removes its partial files."""
        self._stopping = True
        if self.render_thread is not None and self.render_thread.is_alive():
            self.render_thread.join(render_timeout)
        self.state.stop()
        self.server.stop()
