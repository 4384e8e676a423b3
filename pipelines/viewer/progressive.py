"""The progressive render loop of one browser tab.

Every camera message calls :meth:`ProgressiveLoop.request`, which bumps a generation counter. A worker
thread renders the newest request at the preview width at once (a moving camera gets a frame per
preview render, whatever the message rate), then, once no new request has come for ``settle_s``,
refines through :func:`refine_widths` up to the full width. A new request cancels a refinement in
progress (the render function is handed ``cancelled()``; see :mod:`pipelines.viewer.live`) and the loop
starts again from the preview. The preview itself always finishes and is shown, even when the camera has
moved on meanwhile (it is the motion feedback); stale refinements are never shown.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["ProgressiveLoop", "refine_widths"]


def refine_widths(preview: int, full: int, steps: int = 2) -> list[int]:
    """Widths from ``preview`` to ``full``: the preview, then about ``steps`` refinements whose pixel
    counts grow geometrically (each costs about twice the one before), ending exactly at ``full``."""
    preview, full = int(preview), int(full)
    if full <= preview:
        return [full]
    ratio = (full / preview) ** (1.0 / steps)
    widths = [preview]
    for i in range(1, steps + 1):
        w = int(round(preview * ratio**i / 8.0)) * 8 if i < steps else full
        if w > widths[-1]:
            widths.append(w)
    if widths[-1] != full:
        widths.append(full)
    return widths


@dataclass
class _Request:
    generation: int
    view: Any
    t: float


class ProgressiveLoop:
    """Render the newest view progressively on a worker thread.

    Args:
        render: ``render(view, width, cancelled) -> result``; raises any exception to abandon a
            frame (a :class:`~pipelines.viewer.live.RenderCancelled` is the normal one).
        publish: ``publish(view, width, result, final)``; called on the worker thread.
        widths: ``widths() -> [preview, ..., full]`` (read at the start of every request).
        settle_s: stillness before refining.
        on_error: ``on_error(message)``: a one-line message for a render that failed.
        clock: monotonic seconds (tests pass a fake one).
    """

    def __init__(self, render: Callable, publish: Callable, widths: Callable[[], list[int]],
                 settle_s: float = 0.2, on_error: Callable[[str], None] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self._render, self._publish, self._widths = render, publish, widths
        self.settle_s = settle_s
        self.on_error = on_error
        self.clock = clock
        self._cond = threading.Condition()
        self._request: _Request | None = None
        self._generation = 0
        self._stop = False
        self.cancelled_count = 0
        self.published: list[tuple[int, int, bool]] = []  # (generation, width, final), for tests and status
        self._thread = threading.Thread(target=self._loop, name="pointweave-view-render", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ API
    def request(self, view: Any) -> int:
        """A new camera (or new settings): cancels the frame in progress; returns its generation."""
        with self._cond:
            self._generation += 1
            self._request = _Request(self._generation, view, self.clock())
            self._cond.notify_all()
            return self._generation

    def stop(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._stop = True
            self._generation += 1
            self._cond.notify_all()
        self._thread.join(timeout)

    @property
    def generation(self) -> int:
        return self._generation

    def idle(self, timeout: float = 10.0) -> bool:
        """Wait until the newest request is fully refined (or failed); True if it was."""
        end = time.monotonic() + timeout
        with self._cond:
            while time.monotonic() < end:
                if self._request is None and not self._busy:
                    return True
                self._cond.wait(0.05)
        return False

    # ------------------------------------------------------------------ worker
    _busy = False

    def _stale(self, generation: int) -> bool:
        return self._stop or self._generation != generation

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._request is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                req, self._request = self._request, None
                self._busy = True
            try:
                self._run(req)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _run(self, req: _Request) -> None:
        widths = self._widths()
        gen = req.generation
        for i, width in enumerate(widths):
            final = i == len(widths) - 1
            if i > 0 and not self._settle(gen, req.t):
                self.cancelled_count += 1
                return
            try:
                # the preview runs to the end (a moving camera would otherwise never get a frame)
                cancelled = (lambda: self._stop) if i == 0 else (lambda: self._stale(gen))
                result = self._render(req.view, width, cancelled)
            except Exception as err:  # noqa: BLE001 - a render error must not kill the loop
                from .live import RenderCancelled

                if isinstance(err, RenderCancelled):
                    self.cancelled_count += 1
                    return
                if self.on_error is not None:
                    line = (str(err).splitlines() or [type(err).__name__])[0]
                    self.on_error(f"render failed: {type(err).__name__}: {line}")
                else:
                    traceback.print_exc()
                return
            if i > 0 and self._stale(gen):  # a stale refinement is never shown
                self.cancelled_count += 1
                return
            self._publish(req.view, width, result, final)
            self.published.append((gen, width, final))
            if self._stale(gen):
                self.cancelled_count += 1
                return

    def _settle(self, generation: int, t_request: float) -> bool:
        """Wait until ``settle_s`` after the request; False as soon as a newer request arrives."""
        with self._cond:
            while not self._stale(generation):
                left = t_request + self.settle_s - self.clock()
                if left <= 0:
                    return True
                self._cond.wait(min(left, 0.05))
        return False
