"""The viser server and its page: capture frusta with photos, the featured points, the live render,
the controls, the support overlay, the camera-path editor and the Render button.

Everything shared (scene, controls, path, renders) lives at server level, so a reloaded or second tab
sees the same state; each tab has its own camera and its own :class:`ProgressiveLoop`. Renders run on a
server thread: closing the tab neither stops them nor loses their video, which stays listed (with a
download button) for every tab that connects later. The HTTP side serves viser's own page only; the
renders reach the page over its websocket.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipelines.render.support import MAX_ANGLE_DEG, MAX_SPACINGS
from pointweave.errors import PointWeaveError

from .live import LiveRenderer, LiveSettings, RenderResult, preview_size
from .overlay import tint
from .path_editor import PathModel
from .progressive import ProgressiveLoop, refine_widths
from .source import ViewerSource, splat_arrays, subsample

__all__ = ["LOCAL_HOSTS", "StartCamera", "ViewerApp", "ViewerOptions", "serve_notice", "start_camera", "start_view",
           "viser_camera", "w2c_from_camera"]

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
PREVIEW_WIDTHS = ("64", "80", "96", "128")
FULL_WIDTHS = ("128", "192", "256", "384", "512")
FRUSTUM_SPACINGS = 0.25  # depth of a photo's frustum, in capture spacings
NEAR_SPACINGS = 0.3  # the page's near plane: a frustum the camera sits in is clipped, not drawn over the render


@dataclass
class ViewerOptions:
    """Server options. ``host`` is loopback by default: viser's own default listens on every interface."""

    host: str = "127.0.0.1"
    port: int = 8080
    output_dir: Path = Path("out/view")
    preview_width: int = 80
    full_width: int = 256
    points_shown: int = 30_000
    settle_s: float = 0.25
    quiet: bool = False


def serve_notice(host: str, port: int) -> str | None:
    """The one-line notice for a server reachable from other machines (None when it is local)."""
    if host in LOCAL_HOSTS:
        return None
    return (f"pointweave view: listening on {host}:{port}: anyone who can reach this machine there can view the "
            "scene and start renders (the default, 127.0.0.1, is this machine only)")


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    import viser.transforms as tf

    return tf.SO3.from_matrix(R).wxyz


def _pose(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """viser's ``(wxyz, position)`` (c2w, OpenCV axes, as viser uses) of ``w2c (4, 4)``."""
    R = w2c[:3, :3].T
    return _quat_from_matrix(R), -R @ w2c[:3, 3]


def w2c_from_camera(wxyz, position) -> np.ndarray:
    """OpenCV ``w2c (4, 4)`` of a viser camera (``wxyz``/``position``: c2w in OpenCV axes)."""
    import viser.transforms as tf

    R = tf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ np.asarray(position, dtype=np.float64)
    return out


@dataclass
class StartCamera:
    """The camera a tab opens at, in viser's terms: ``position``, ``look_at``, ``up`` (world), ``wxyz``
    (c2w, OpenCV axes), vertical ``fov`` (radians), and the capture view ``index`` it is."""

    index: int
    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    wxyz: np.ndarray
    fov: float


def start_view(capture_w2c: np.ndarray) -> int:
    """The capture view a tab opens at: the photo whose centre is nearest the centroid of the photos'
    centres (the middle of a capture path; on a ring, the first of the photos nearest its middle)."""
    w2c = np.asarray(capture_w2c, dtype=np.float64)
    centres = -np.einsum("nji,nj->ni", w2c[:, :3, :3], w2c[:, :3, 3])
    return int(np.argmin(np.linalg.norm(centres - centres.mean(0), axis=1)))


def viser_camera(w2c: np.ndarray, look_distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(position, look_at, up)`` of viser's camera at OpenCV ``w2c (4, 4)`` (x right, y down, z forward):
    the camera's centre, the point ``look_distance`` ahead on its optical axis, and its own up (−y), so
    viser's look-at camera has exactly the photo's orientation."""
    w2c = np.asarray(w2c, dtype=np.float64)
    R = w2c[:3, :3]
    position = -R.T @ w2c[:3, 3]
    return position, position + R[2] * float(look_distance), -R[1]


def start_camera(capture_w2c: np.ndarray, capture_fov, look_distance: float) -> StartCamera:
    """:class:`StartCamera` of :func:`start_view`'s photo, with that photo's vertical FOV."""
    i = start_view(capture_w2c)
    M = np.asarray(capture_w2c, dtype=np.float64)[i]
    position, look_at, up = viser_camera(M, look_distance)
    wxyz, _ = _pose(M)
    return StartCamera(i, position, look_at, up, np.asarray(wxyz, dtype=np.float64), float(capture_fov[i]))


def _point_size(xyz: np.ndarray, spacing: float) -> float:
    """The median distance between neighbouring points (so the cloud reads as a surface, not as blobs)."""
    if len(xyz) < 2:
        return 0.02 * spacing
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xyz).query(xyz, k=2)
    size = 0.35 * float(np.median(d[:, 1]))
    return size if np.isfinite(size) and size > 0 else 0.02 * spacing


def _with(options: tuple[str, ...], value: int) -> tuple[str, ...]:
    """Dropdown options including ``value`` (a width given on the command line), in numeric order."""
    return tuple(sorted({*options, str(int(value))}, key=int))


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
    """``pointweave view``'s server (see the module docstring). ``close()`` stops it."""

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
        H, W = source.encode_size
        self.path = PathModel(size=(H, W))
        self.loops: dict[int, ProgressiveLoop] = {}
        self.placed: set[int] = set()  # tabs whose camera was put at the start photo
        self.last: dict[int, dict] = {}
        self.renders: list[dict] = []
        self.render_thread: threading.Thread | None = None
        self.errors: list[str] = []
        self._lock = threading.Lock()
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
        self._build_gui()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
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
        self.status.content = f"**error:** {message}"

    def info(self, message: str) -> None:
        self.status.content = message
        self.say(message)

    def _guard(self, fn: Callable) -> Callable:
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

    # ------------------------------------------------------------------ scene
    def _build_scene(self) -> None:
        from pipelines.render.trajectories import world_up

        src, scene = self.source, self.server.scene
        w2c = src.capture_w2c.numpy()
        up = world_up(src.capture_w2c).numpy()
        scene.set_up_direction(tuple(float(x) for x in up))
        spacing = max(self.live.capture.spacing, 1e-6)
        self.frusta = []
        for i, (M, fov, aspect, thumb) in enumerate(zip(w2c, src.capture_fov, src.capture_aspect, src.thumbs,
                                                        strict=True)):
            wxyz, pos = _pose(M)
            self.frusta.append(scene.add_camera_frustum(f"/capture/{i:03d}_{src.names[i]}", fov=float(fov),
                                                        aspect=float(aspect), scale=FRUSTUM_SPACINGS * spacing,
                                                        thickness=1.5, thickness_units="screen", image=thumb,
                                                        wxyz=wxyz,
                                                        position=pos, color=(40, 40, 40)))
        self.cloud = None
        self._show_points(self.options.points_shown)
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
        self.splats = None
        self.splat_arrays = None
        self._show_splats(self.options.points_shown)

    def _show_splats(self, budget: int) -> None:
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
            self.splats.visible = bool(getattr(self, "g_splats", None) is not None and self.g_splats.value)

    def _show_points(self, budget: int) -> None:
        xyz, rgb = subsample(self.source.cloud_xyz, self.source.cloud_rgb, int(budget))
        if self.cloud is not None:
            self.cloud.remove()
        self.cloud = self.server.scene.add_point_cloud("/points", points=xyz.astype(np.float32),
                                                       colors=(np.clip(rgb, 0, 1) * 255).astype(np.uint8),
                                                       point_size=_point_size(xyz, self.live.capture.spacing),
                                                       point_shape="rounded")
        self.points_visible = True

    def _draw_path(self) -> None:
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
            wxyz, pos = _pose(key.w2c)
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
        rows = [f"{i + 1}: FOV {k.fov:.0f}°" for i, k in enumerate(self.path.keyframes)]
        self.key_list.content = ("**keyframes:** " + ", ".join(rows) + f" — {self.path.num_frames} frames") \
            if rows else "no keyframes yet: move to a view and press *Add keyframe*"

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui, src = self.server.gui, self.source
        n = len(src.names)
        self.status = gui.add_markdown(f"{src.kind} **{src.path.name}**: {n} views, "
                                       f"{len(src.cloud_xyz)} featured points "
                                       f"({'trained' if src.info.trained else 'UNTRAINED'} {src.info.preset} model)")
        with gui.add_folder("Live render"):
            self.readout = gui.add_markdown("waiting for the browser's camera")
            self.support_text = gui.add_markdown("")
            self.g_overlay = gui.add_checkbox("Support overlay", initial_value=False,
                                              hint=f"tint the view red beyond {MAX_SPACINGS:g} capture spacings or "
                                                   f"{MAX_ANGLE_DEG:g} deg from the nearest photo")
            self.g_K = gui.add_slider("K (candidates per ray)", min=1, max=40, step=1,
                                      initial_value=int(self.settings.K or 20))
            from pointweave.model.budget import BUDGET_SETTINGS

            budgets = ("preset", *BUDGET_SETTINGS)
            self.g_budget = gui.add_dropdown("Point budget", budgets,
                                             initial_value=self.settings.point_budget
                                             if self.settings.point_budget in budgets else "preset",
                                             disabled=src.kind != "scene")
            self.g_full = gui.add_dropdown("Render width", _with(FULL_WIDTHS, self.settings.full_width),
                                           initial_value=str(self.settings.full_width))
            self.g_preview = gui.add_dropdown("Preview width", _with(PREVIEW_WIDTHS, self.settings.preview_width),
                                              initial_value=str(self.settings.preview_width))
            self.g_views = gui.add_slider("Context views per frame", min=1, max=max(2, min(8, n)), step=1,
                                          initial_value=self.settings.views, disabled=src.kind != "scene")
        with gui.add_folder("Scene"):
            self.g_frusta = gui.add_checkbox("Photos (frusta)", initial_value=True)
            self.g_points = gui.add_checkbox("Featured points", initial_value=True)
            # off by default: under software WebGL (a browser without a GPU) viser's splat shader washes the page out
            self.g_splats = gui.add_checkbox("Gaussian splats", initial_value=False,
                                             hint="the encoded points as 3D Gaussians (as `pointweave export-splat` "
                                                  "writes them; needs a browser with GPU WebGL)")
            self.g_points_n = gui.add_slider("Points shown", min=1000, max=max(2000, min(500_000, len(src.cloud_xyz))),
                                             step=1000, initial_value=min(self.options.points_shown,
                                                                          max(2000, len(src.cloud_xyz))))
        with gui.add_folder("Camera path"):
            self.key_list = gui.add_markdown("no keyframes yet: move to a view and press *Add keyframe*")
            self.g_add = gui.add_button("Add keyframe (current view)")
            self.g_sel = gui.add_number("Keyframe #", initial_value=1, min=1, step=1)
            with gui.add_folder("Edit keyframe", expand_by_default=False):
                self.g_goto = gui.add_button("Go to keyframe")
                self.g_up = gui.add_button("Move earlier")
                self.g_down = gui.add_button("Move later")
                self.g_remove = gui.add_button("Remove keyframe")
                self.g_set_fov = gui.add_button("Set its FOV to the FOV below")
                self.g_clear = gui.add_button("Clear all keyframes")
            self.g_fov = gui.add_number("FOV (deg, view and new keyframes)", initial_value=float(
                np.degrees(src.capture_fov[0])), min=1.0, max=179.0, step=0.5)
            self.g_seconds = gui.add_number("Duration (s)", initial_value=self.path.seconds, min=0.1, step=0.1)
            self.g_fps = gui.add_number("FPS", initial_value=self.path.fps, min=1, max=240, step=1)
            self.g_loop = gui.add_checkbox("Loop", initial_value=False)
            H, W = self.path.size
            self.g_size = gui.add_text("Video size (WxH)", initial_value=f"{W}x{H}")
            self.g_scrub = gui.add_slider("Scrub", min=0.0, max=1.0, step=0.001, initial_value=0.0)
            self.g_name = gui.add_text("File name", initial_value="camera_path.json")
            self.g_save = gui.add_button("Save camera_path.json")
            self.g_load_path = gui.add_text("Load from (path)", initial_value="",
                                            disabled=self.options.host not in LOCAL_HOSTS)
            self.g_load = gui.add_button("Load")
            self.g_upload = gui.add_upload_button("Upload camera_path.json", mime_type="application/json")
            self.g_render = gui.add_button("Render fly-through", color="green")
            self.g_progress = gui.add_progress_bar(0.0, visible=False)
            self.render_text = gui.add_markdown("")
        self.downloads = gui.add_folder("Renders")

        g = self._guard
        self.g_overlay.on_update(g(lambda _: self._setting("support_overlay", self.g_overlay.value)))
        self.g_K.on_update(g(lambda _: self._setting("K", int(self.g_K.value))))
        self.g_budget.on_update(g(lambda _: self._budget()))
        self.g_full.on_update(g(lambda _: self._setting("full_width", int(self.g_full.value))))
        self.g_preview.on_update(g(lambda _: self._setting("preview_width", int(self.g_preview.value))))
        self.g_views.on_update(g(lambda _: self._views()))
        self.g_frusta.on_update(g(lambda _: [setattr(f, "visible", self.g_frusta.value) for f in self.frusta]))
        self.g_points.on_update(g(lambda _: setattr(self.cloud, "visible", self.g_points.value)))
        self.g_points_n.on_update(g(lambda _: self._points_budget()))
        self.g_splats.on_update(g(lambda _: self._splats_visible()))
        self.g_add.on_click(g(self._add_key))
        self.g_goto.on_click(g(self._goto_key))
        self.g_up.on_click(g(lambda _: self._move_key(-1)))
        self.g_down.on_click(g(lambda _: self._move_key(1)))
        self.g_remove.on_click(g(self._remove_key))
        self.g_set_fov.on_click(g(self._set_key_fov))
        self.g_clear.on_click(g(lambda _: (self.path.clear(), self._draw_path())))
        self.g_seconds.on_update(g(lambda _: (self.path.set_timing(seconds=float(self.g_seconds.value)),
                                              self._draw_path())))
        self.g_fps.on_update(g(lambda _: (self.path.set_timing(fps=float(self.g_fps.value)), self._draw_path())))
        self.g_loop.on_update(g(lambda _: (setattr(self.path, "loop", bool(self.g_loop.value)), self._draw_path())))
        self.g_size.on_update(g(lambda _: self._video_size()))
        self.g_fov.on_update(g(lambda _: self._fov_to_cameras()))
        self.g_scrub.on_update(g(self._scrub))
        self.g_save.on_click(g(self._save))
        self.g_load.on_click(g(lambda _: self._load(self.g_load_path.value)))
        self.g_upload.on_upload(g(self._upload))
        self.g_render.on_click(g(self._render_click))
        self._draw_path()

    # ------------------------------------------------------------------ clients
    def _connect(self, client) -> None:
        cid = client.client_id

        def render(view, width, cancelled):
            w2c, fov, aspect, window_px = view
            coarse = width == self.settings.preview_width < self.settings.full_width  # the first of several
            size = preview_size(aspect, width, window_px) if coarse else None
            return self.live.render(w2c, fov, aspect, width, cancelled, size=size)

        def publish(view, width, result: RenderResult, final: bool):
            image = result.image
            if self.settings.support_overlay and result.support is not None:
                image = tint(image, result.support)
            client.scene.set_background_image(image, format="jpeg", jpeg_quality=90)
            self._report(cid, result, final)

        loop = ProgressiveLoop(render, publish, self._widths, settle_s=self.options.settle_s,
                               on_error=self.error)
        with self._lock:
            self.loops[cid] = loop
            self.placed.discard(cid)

        @client.camera.on_update
        def _(camera) -> None:
            self._request(cid, camera)

        self._request(cid, client.camera)

    def _place(self, client) -> None:
        """Put a new tab's camera at the start photo (:attr:`start`). viser's initial camera says where a
        tab opens, but the tab reports whatever camera it has (a reloaded page its last one, the default one
        if the initial pose came late), so the first report is answered with the start pose itself."""
        s = self.start
        with client.atomic():
            client.camera.fov = s.fov
            client.camera.up_direction = s.up
            client.camera.position = s.position
            client.camera.look_at = s.look_at

    def _disconnect(self, client) -> None:
        with self._lock:
            loop = self.loops.pop(client.client_id, None)
            self.placed.discard(client.client_id)
        if loop is not None:
            loop.stop(timeout=0.1)

    def _request(self, cid: int, camera) -> None:
        try:
            if camera.update_timestamp == 0.0:
                return
            if cid not in self.placed:
                self.placed.add(cid)
                self._place(camera.client)
            w2c = w2c_from_camera(camera.wxyz, camera.position)
            aspect = camera.aspect if camera.image_height else 1.0
            window_px = int(camera.image_width) * int(camera.image_height)
            view = (w2c, float(camera.fov), float(aspect), window_px)
        except Exception:  # noqa: BLE001 - a half-initialised camera message: wait for the next
            return
        loop = self.loops.get(cid)
        if loop is not None:
            self.last.setdefault(cid, {})["view"] = view
            loop.request(view)

    def _rerender(self) -> None:
        with self._lock:
            items = list(self.loops.items())
        for cid, loop in items:
            view = self.last.get(cid, {}).get("view")
            if view is not None:
                loop.request(view)

    def _widths(self) -> list[int]:
        return refine_widths(self.settings.preview_width, self.settings.full_width)

    def _report(self, cid: int, result: RenderResult, final: bool) -> None:
        state = self.last.setdefault(cid, {})
        h, w = result.image.shape[:2]
        key = "full" if final else ("preview" if result.width == self.settings.preview_width else "refine")
        state[key] = (w, h, result.ms)
        if result.encode_ms > 0:
            state["encode"] = (result.encode_ms, list(result.views))
        state["count"] = state.get("count", 0) + 1
        state["digest"] = float(result.image.astype(np.float32).mean())
        state["latest"] = result
        parts = []
        for label in ("preview", "refine", "full"):
            if label in state:
                pw, ph, ms = state[label]
                parts.append(f"{label} {pw}×{ph}: **{ms:.0f} ms**")
        text = " · ".join(parts) + f"  \nviews: {', '.join(result.views)}"
        if "encode" in state:
            ms, views = state["encode"]
            text += f"  \nlast new context set: encoded in {ms:.0f} ms ({', '.join(views)})"
        self.readout.content = text
        if result.support is not None:
            self.support_text.content = result.support.text(self.source.names)

    # ------------------------------------------------------------------ settings
    def _setting(self, name: str, value) -> None:
        setattr(self.settings, name, value)
        self._rerender()

    def _budget(self) -> None:
        name = None if self.g_budget.value == "preset" else self.g_budget.value
        self.live.set_point_budget(name)
        self.info(f"point budget {self.g_budget.value}: context sets are encoded again as they are needed")
        self._rerender()

    def _views(self) -> None:
        self.live.set_views(int(self.g_views.value))
        self._rerender()

    def _splats_visible(self) -> None:
        if self.splats is not None:
            self.splats.visible = bool(self.g_splats.value)

    def _points_budget(self) -> None:
        visible = self.g_points.value
        self._show_points(int(self.g_points_n.value))
        self.cloud.visible = visible

    # ------------------------------------------------------------------ path editor
    def _selected(self) -> int:
        i = int(self.g_sel.value) - 1
        if not 0 <= i < len(self.path.keyframes):
            raise IndexError(f"no keyframe #{i + 1}: the path has {len(self.path.keyframes)}")
        return i

    def _add_key(self, event) -> None:
        camera = event.client.camera
        w2c = w2c_from_camera(camera.wxyz, camera.position)
        fov = float(np.degrees(camera.fov)) if camera.fov else float(self.g_fov.value)
        index = self.path.add(w2c, fov=fov, aspect=float(camera.aspect) if camera.image_height else None)
        self.g_sel.value = index + 1
        self._draw_path()

    def add_keyframe(self, w2c: np.ndarray, fov_deg: float | None = None) -> int:
        """Programmatic twin of *Add keyframe* (scripts and tests)."""
        index = self.path.add(w2c, fov=fov_deg)
        self._draw_path()
        return index

    def _goto_key(self, event) -> None:
        key = self.path.keyframes[self._selected()]
        self.move_camera(event.client, key.w2c, key.fov)

    def _move_key(self, offset: int) -> None:
        self.g_sel.value = self.path.move(self._selected(), offset) + 1
        self._draw_path()

    def _remove_key(self, _) -> None:
        self.path.remove(self._selected())
        self.g_sel.value = max(1, min(int(self.g_sel.value), len(self.path.keyframes)))
        self._draw_path()

    def _set_key_fov(self, _) -> None:
        self.path.set_fov(self._selected(), float(self.g_fov.value))
        self._draw_path()

    def _fov_to_cameras(self) -> None:
        """The FOV box sets every tab's camera FOV (so the live view shows it and new keyframes take it)."""
        fov = float(np.radians(float(self.g_fov.value)))
        for client in self.server.get_clients().values():
            client.camera.fov = fov

    def _video_size(self) -> None:
        from pipelines.sizes import parse_size

        self.path.size = parse_size(self.g_size.value)
        self._draw_path()

    def _scrub(self, event) -> None:
        if not self.path.keyframes or event.client is None:
            return
        w2c, fov = self.path.at(float(self.g_scrub.value))
        self.move_camera(event.client, w2c, fov)

    def move_camera(self, client, w2c: np.ndarray, fov_deg: float | None = None) -> None:
        """Put a tab's camera at ``w2c`` (the live render follows)."""
        wxyz, pos = _pose(np.asarray(w2c, dtype=np.float64))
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
        self.path.set_timing(seconds=float(self.g_seconds.value), fps=float(self.g_fps.value))
        out = self.path.save(self._path_file(name), similarity=self.source.similarity)
        self.info(f"saved {out} ({len(self.path.keyframes)} keyframes, {self.path.num_frames} frames at "
                  f"{self.path.fps:g} fps)")
        return out

    def _save(self, event) -> None:
        out = self.save_path(self.g_name.value)
        if event.client is not None:
            event.client.send_file_download(out.name, out.read_bytes())

    def load_path(self, path: str | Path) -> None:
        if not str(path).strip():
            raise ValueError("type the path of a camera_path.json to load (or upload one)")
        self.path = PathModel.load(Path(str(path).strip()).expanduser(), similarity=self.source.similarity)
        self.g_seconds.value, self.g_fps.value, self.g_loop.value = self.path.seconds, self.path.fps, self.path.loop
        self.g_size.value = f"{self.path.size[1]}x{self.path.size[0]}"
        self._draw_path()
        note = f" (note: {self.path.notes[0]})" if self.path.notes else ""
        self.info(f"loaded {path}: {len(self.path.keyframes)} keyframes, {self.path.seconds:g} s at "
                  f"{self.path.fps:g} fps{note}")

    def _load(self, text: str) -> None:
        if self.options.host not in LOCAL_HOSTS:
            raise ValueError("loading by path is for a local server only; upload the file instead")
        self.load_path(text)

    def _upload(self, _) -> None:
        upload = self.g_upload.value
        with tempfile.TemporaryDirectory() as tmp:
            name = Path(upload.name or "camera_path.json").name
            path = Path(tmp) / name
            path.write_bytes(upload.content)
            try:
                self.load_path(path)
            except PointWeaveError as err:
                raise ValueError(str(err).replace(str(path), name)) from None

    # ------------------------------------------------------------------ Render
    def _render_click(self, _) -> None:
        self.start_render()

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
            self.g_progress.value = 100.0 * done / total
            self.render_text.content = f"rendering {video.name}: frame {done}/{total}"

        run_cfg = replace(cfg, trajectory=str(path_file), size=None, K=self.settings.K, progress=False,
                          overwrite=False, output_format="mp4", ply=None, on_frame=on_frame,
                          point_budget=self.settings.point_budget, encode_size=src.encode_size,
                          context=views if views >= 2 else None, fixed_context=False, scene_dir=None)

        def job() -> None:
            from pipelines.render.flythrough import run_flythrough, run_render

            t0 = time.perf_counter()
            try:
                if src.kind == "ply":
                    summary = run_render(src.path, video, run_cfg)
                else:
                    summary = run_flythrough(src.path, video, run_cfg)
            except KeyboardInterrupt:
                self.render_text.content = "render abandoned (the viewer was stopped)"
                return
            except Exception as err:  # noqa: BLE001 - reported as one line; the server carries on
                self.g_progress.visible = False
                self.render_text.content = f"**render failed:** {_one_line(err)}"
                self.error(f"render failed: {_one_line(err)}")
                if not isinstance(err, PointWeaveError):
                    traceback.print_exc()
                return
            outputs = {k: Path(v) for k, v in summary["outputs"].items()}
            self.renders.append({"video": outputs["video"], "outputs": outputs, "summary": summary})
            self.g_progress.value = 100.0
            self.render_text.content = (f"done in {time.perf_counter() - t0:.0f} s: **{outputs['video']}** "
                                        f"({summary['frames']} frames at {summary['fps']:g} fps, "
                                        f"{summary['video_size'][1]}x{summary['video_size'][0]})")
            self.say(f"rendered {outputs['video']}")
            with self.downloads:
                button = self.server.gui.add_button(f"Download {outputs['video'].name}", icon=None)
            files = [outputs["video"], outputs["contact"], outputs["cameras"]]

            @button.on_click
            def _(event) -> None:
                if event.client is not None:
                    for f in files:
                        if f.is_file():
                            event.client.send_file_download(f.name, f.read_bytes())

        self.g_progress.value = 0.0
        self.g_progress.visible = True
        self.render_text.content = f"rendering {video.name} from {path_file.name} ..."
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
        with self._lock:
            loops, self.loops = list(self.loops.values()), {}
        for loop in loops:
            loop.stop(timeout=1.0)
        self.server.stop()
