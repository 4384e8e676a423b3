"""pycolmap's glog and Python's signal handlers (imported first by :mod:`ingest`).

Importing pycolmap installs glog's failure-signal handler for SIGTERM/SIGINT at the C level, which
kills the process without Python's cleanup (a SIGTERM during an ingest left a `.scene.partial.*`
folder behind). Re-installing Python's own handlers keeps Ctrl-C/SIGTERM a KeyboardInterrupt (the
CLI's handler), so atomic outputs are removed.
"""

from __future__ import annotations

import signal
import threading

__all__ = ["restore_signal_handlers"]

_SIGNALS = {signal.SIGTERM, signal.SIGINT}


def restore_signal_handlers() -> None:
    """Put Python's SIGTERM/SIGINT handlers back at the C level (pycolmap's glog replaces them at
    import and again while mapping)."""
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            handler = signal.getsignal(sig)
            if handler is not None:
                signal.signal(sig, handler)


# SIGTERM/SIGINT are held (blocked, not lost) while pycolmap loads: between glog installing its handler
# and the line below putting Python's back, a SIGTERM printed glog's native stack trace and exited -15
# (1 of 5 SIGTERMs sent 5 % into an ingest, tests/ingest/test_ingest_sigterm.py). Unblocked, a held signal
# reaches Python's handler. Threads pycolmap starts meanwhile keep them blocked, so signals go to the
# main thread.
_main = threading.current_thread() is threading.main_thread()
_held = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS) if _main else None
try:
    # Pillow before pycolmap: pycolmap's wheel carries its own zlib, and with it loaded first Pillow's PNG
    # writer frees a zlib stream with the other copy's deflateEnd and aborts ("free(): invalid pointer")
    import PIL.Image  # noqa: F401, E402
    import pycolmap  # noqa: F401, E402  (imported here, once, so the signal handlers can be put back)
finally:
    restore_signal_handlers()
    if _held is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, _held)
