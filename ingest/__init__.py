"""ingest: photos, videos and dataset files -> posed Scenes.

Conventions of other projects are converted here and only here: every Scene holds OpenCV
world-to-camera poses and pinhole pixel intrinsics, with per-view near/far where known.
This package imports ``pointweave`` but never ``pipelines``.
"""

from __future__ import annotations

import os
import signal
import threading

import pycolmap  # noqa: F401  (imported here, once, so the signal handlers can be put back below)

from .errors import IngestError


# Importing pycolmap installs glog's failure-signal handler for SIGTERM/SIGINT at the C level, which
# kills the process without Python's cleanup (a SIGTERM during an ingest left a `.scene.partial.*`
# folder behind). Re-installing Python's own handlers keeps Ctrl-C/SIGTERM a KeyboardInterrupt (the
# CLI's handler), so atomic outputs are removed.
def restore_signal_handlers() -> None:
    """Put Python's SIGTERM/SIGINT handlers back at the C level (pycolmap's glog replaces them at
    import and again while mapping)."""
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            handler = signal.getsignal(sig)
            if handler is not None:
                signal.signal(sig, handler)


restore_signal_handlers()

__all__ = ["IngestError", "ingest_any"]


def ingest_any(source: str | os.PathLike, out: str | os.PathLike, fmt: str | None = None, sfm=None,
               video=None, options=None, overwrite: bool = False):
    """Any supported input -> Scene folder ``out``. ``fmt`` (see :data:`ingest.detect.FORMATS`)
    defaults to :func:`ingest.detect.detect_format`. Returns ``(Scene, IngestReport)``."""
    from .detect import FORMATS, detect_format

    fmt = fmt or detect_format(source)
    if fmt not in FORMATS:
        raise IngestError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt == "photos":
        from .detect import photo_folder
        from .photos import ingest_photos

        return ingest_photos(photo_folder(source), out, sfm, overwrite=overwrite)
    if fmt == "video":
        from .video import ingest_video

        return ingest_video(source, out, video, sfm, overwrite=overwrite)
    from .formats import get_importer

    return get_importer(fmt)(source, out, options, overwrite=overwrite)
