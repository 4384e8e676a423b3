"""pycolmap's glog and Python's signal handlers (imported first by :mod:`ingest`).

Importing pycolmap installs glog's failure-signal handler for SIGTERM/SIGINT at the C level, which
kills the process without Python's cleanup (a SIGTERM during an ingest left a `.scene.partial.*`
folder behind). Re-installing Python's own handlers keeps Ctrl-C/SIGTERM a KeyboardInterrupt (the
CLI's handler), so atomic outputs are removed.
"""

from __future__ import annotations

import signal
import threading

import pycolmap  # noqa: F401  (imported here, once, so the signal handlers can be put back below)

__all__ = ["restore_signal_handlers"]


def restore_signal_handlers() -> None:
    """Put Python's SIGTERM/SIGINT handlers back at the C level (pycolmap's glog replaces them at
    import and again while mapping)."""
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            handler = signal.getsignal(sig)
            if handler is not None:
                signal.signal(sig, handler)


restore_signal_handlers()
