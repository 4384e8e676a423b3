"""What the viewer renders now: each tab's camera, its progressive loop and latest renders, and the
conversions between viser's camera and OpenCV ``w2c``.

The renderer behind it (:class:`~pipelines.viewer.live.LiveRenderer`) holds the current context
set and the encode cache; :class:`RenderState` holds, per tab (viser client id), the
:class:`~pipelines.viewer.progressive.ProgressiveLoop` that turns camera moves into a preview and its
refinements, the last view asked for, and what the latest renders measured (the readout).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pointweave import poses

from .live import LiveRenderer, LiveSettings, RenderResult, preview_size
from .overlay import tint
from .progressive import ProgressiveLoop, refine_widths

__all__ = ["RenderState", "StartCamera", "pose_of", "start_camera", "start_view", "viser_camera",
           "w2c_from_camera"]


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    import viser.transforms as tf

    return tf.SO3.from_matrix(R).wxyz


def pose_of(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    centres = poses.centres(np.asarray(capture_w2c, dtype=np.float64))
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
    wxyz, _ = pose_of(M)
    return StartCamera(i, position, look_at, up, np.asarray(wxyz, dtype=np.float64), float(capture_fov[i]))


def readout_text(state: dict, result: RenderResult) -> str:
    """The live-render readout: each stage's size and time, the views, the last new context set."""
    parts = []
    for label in ("preview", "refine", "full"):
        if label in state:
            pw, ph, ms = state[label]
            parts.append(f"{label} {pw}×{ph}: **{ms:.0f} ms**")
    text = " · ".join(parts) + f"  \nviews: {', '.join(result.views)}"
    if "encode" in state:
        ms, views = state["encode"]
        text += f"  \nlast new context set: encoded in {ms:.0f} ms ({', '.join(views)})"
    return text


class RenderState:
    """Per-tab render state behind one :class:`LiveRenderer` (shared by every tab).

    Attributes:
        live: the renderer (context sets, encode cache).
        settings: the live settings every tab renders with (K, widths, views, overlay).
        loops: viser client id -> that tab's :class:`ProgressiveLoop`.
        last: client id -> ``{"view": (w2c, fov, aspect, window_px), "preview"/"refine"/"full": (w, h, ms),
            "encode": (ms, views), "count", "digest", "latest": RenderResult}``.
        start: where a new tab's camera is put (set once the scene is built).
    """

    def __init__(self, live: LiveRenderer, settings: LiveSettings, settle_s: float,
                 on_error: Callable[[str], None], on_report: Callable[[str, RenderResult], None]):
        self.live = live
        self.settings = settings
        self.settle_s = settle_s
        self.on_error = on_error
        self.on_report = on_report
        self.loops: dict[int, ProgressiveLoop] = {}
        self.placed: set[int] = set()  # tabs whose camera was put at the start photo
        self.last: dict[int, dict] = {}
        self.start: StartCamera | None = None
        self._lock = threading.Lock()

    def widths(self) -> list[int]:
        return refine_widths(self.settings.preview_width, self.settings.full_width)

    def connect(self, client) -> None:
        """Give a new tab its loop and render its camera as soon as it reports one."""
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
            self.report(cid, result, final)

        loop = ProgressiveLoop(render, publish, self.widths, settle_s=self.settle_s, on_error=self.on_error)
        with self._lock:
            self.loops[cid] = loop
            self.placed.discard(cid)

        @client.camera.on_update
        def _(camera) -> None:
            self.request(cid, camera)

        self.request(cid, client.camera)

    def place(self, client) -> None:
        """Put a new tab's camera at the start photo (:attr:`start`). viser's initial camera says where a
        tab opens, but the tab reports whatever camera it has (a reloaded page its last one, the default one
        if the initial pose came late), so the first report is answered with the start pose itself."""
        s = self.start
        with client.atomic():
            client.camera.fov = s.fov
            client.camera.up_direction = s.up
            client.camera.position = s.position
            client.camera.look_at = s.look_at

    def disconnect(self, client) -> None:
        with self._lock:
            loop = self.loops.pop(client.client_id, None)
            self.placed.discard(client.client_id)
        if loop is not None:
            loop.stop(timeout=0.1)

    def request(self, cid: int, camera) -> None:
        """Ask tab ``cid``'s loop for a render of viser's ``camera``."""
        try:
            if camera.update_timestamp == 0.0:
                return
            if cid not in self.placed:
                self.placed.add(cid)
                self.place(camera.client)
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

    def rerender(self) -> None:
        """Render every tab's last view again (after a setting changed)."""
        with self._lock:
            items = list(self.loops.items())
        for cid, loop in items:
            view = self.last.get(cid, {}).get("view")
            if view is not None:
                loop.request(view)

    def set(self, name: str, value) -> None:
        """Change one live setting and render again."""
        setattr(self.settings, name, value)
        self.rerender()

    def report(self, cid: int, result: RenderResult, final: bool) -> None:
        state = self.last.setdefault(cid, {})
        h, w = result.image.shape[:2]
        key = "full" if final else ("preview" if result.width == self.settings.preview_width else "refine")
        state[key] = (w, h, result.ms)
        if result.encode_ms > 0:
            state["encode"] = (result.encode_ms, list(result.views))
        state["count"] = state.get("count", 0) + 1
        state["digest"] = float(result.image.astype(np.float32).mean())
        state["latest"] = result
        self.on_report(readout_text(state, result), result)

    def stop(self) -> None:
        """Stop every tab's loop."""
        with self._lock:
            loops, self.loops = list(self.loops.values()), {}
        for loop in loops:
            loop.stop(timeout=1.0)
