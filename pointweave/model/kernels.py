"""Small C kernels compiled with the system C compiler at first use, loaded through ctypes.

Why plain C + ctypes and not ``torch.utils.cpp_extension.load_inline``: the kernels need no
ATen (they read and write raw float/int buffers), and without the torch headers a build takes
about a second instead of about a minute, so a fresh clone or a CI run pays almost nothing.
ctypes releases the GIL during a call, so :func:`parallel_ranges` runs slices on several threads.

Each kernel is built for one instruction set, chosen by the CPU's features (:func:`isa`):
``avx512`` (x86-64-v4: AVX-512 F/BW/CD/DQ/VL), ``avx2`` (x86-64-v3: AVX2 + FMA), or ``portable``
(the compiler's baseline: SSE2 on x86-64, the default target elsewhere), never ``-march=native``,
so a library built on one machine means the same thing on another. ``$POINTWEAVE_KERNEL_ISA``
forces one (``avx512|avx2|portable``; ``auto`` is the default); forcing one this CPU cannot run
is refused with one warning line and the best supported one is used.

Built once per (source, compiler, flags) into ``$POINTWEAVE_KERNEL_CACHE`` (default
``~/.cache/pointweave/kernels``), under a temporary name and then renamed, so concurrent first
uses never see a half-written library. Nothing is downloaded. When no compiler is found or the
build fails, :func:`load` returns None after one warning line and callers use their PyTorch path.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

__all__ = ["load", "cache_dir", "parallel_ranges", "enabled", "isa", "supported_isas", "ISAS", "DISABLE_ENV", "ISA_ENV"]

# set to 1 to force the PyTorch reference paths everywhere: no C kernel (KNN, attention) and the
# module forward of the decoder (bit-for-bit comparisons, debugging)
DISABLE_ENV = "POINTWEAVE_NO_KERNELS"
# auto (default), avx512, avx2 or portable: the instruction set the kernels are built for
ISA_ENV = "POINTWEAVE_KERNEL_ISA"
ISAS = ("avx512", "avx2", "portable")
# what /proc/cpuinfo must list for each level (x86-64-v4 and -v3 as the psABI defines them)
_CPU_NEEDS = {
    "avx512": {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl", "avx2", "fma", "bmi2"},
    "avx2": {"avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe"},
}
_ISA_FLAGS: dict[str, tuple[tuple[str, ...], ...]] = {
    "avx512": (("-march=x86-64-v4", "-mtune=generic"),
               ("-mavx512f", "-mavx512bw", "-mavx512cd", "-mavx512dq", "-mavx512vl", "-mavx2", "-mfma", "-mbmi2")),
    "avx2": (("-march=x86-64-v3", "-mtune=generic"), ("-mavx2", "-mfma", "-mbmi", "-mbmi2", "-mf16c")),
    "portable": ((),),
}


def enabled() -> bool:
    """False when ``$POINTWEAVE_NO_KERNELS`` asks for the reference paths."""
    return os.environ.get(DISABLE_ENV, "") in ("", "0")
_FLAGS = ["-O3", "-shared", "-fPIC", "-std=gnu11", "-fno-math-errno", "-Wno-psabi"]
_lock = threading.Lock()
_loaded: dict[tuple[str, str], ctypes.CDLL | None] = {}
_warned: set[str] = set()
_NO_COMPILER = "no C compiler"


def cache_dir() -> Path:
    return Path(os.environ.get("POINTWEAVE_KERNEL_CACHE", Path.home() / ".cache" / "pointweave" / "kernels"))


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _accepts(cc: str, flags: tuple[str, ...]) -> bool:
    probe = subprocess.run([cc, *flags, "-E", "-x", "c", "-", "-o", os.devnull], input="", text=True,
                           capture_output=True, timeout=30)
    return probe.returncode == 0


def supported_isas(cpu_flags: str | None = None, machine: str | None = None) -> list[str]:
    """The instruction sets of :data:`ISAS` this CPU runs, fastest first (``portable`` always last)."""
    machine = (machine or platform.machine()).lower()
    if machine not in ("x86_64", "amd64"):
        return ["portable"]
    have = set((cpu_flags if cpu_flags is not None else _cpu_flags()).split())
    return [name for name in ("avx512", "avx2") if _CPU_NEEDS[name] <= have] + ["portable"]


def isa() -> str:
    """The instruction set the kernels are built for: ``$POINTWEAVE_KERNEL_ISA`` if this CPU runs it, else
    the fastest one it runs."""
    supported = supported_isas()
    wanted = os.environ.get(ISA_ENV, "auto").strip().lower() or "auto"
    if wanted == "auto":
        return supported[0]
    if wanted not in ISAS:
        _warn_once(f"isa:{wanted}", f"${ISA_ENV}={wanted!r} is not one of auto, {', '.join(ISAS)}; "
                   f"using {supported[0]}", what="setting")
        return supported[0]
    if wanted not in supported:
        _warn_once(f"isa:{wanted}", f"this CPU cannot run {wanted} (it runs {', '.join(supported)}); "
                   f"using {supported[0]}", what="setting")
        return supported[0]
    return wanted


def _arch_flags(cc: str, name: str) -> list[str]:
    """The compiler flags of instruction set ``name``: the x86-64 microarchitecture level, or the
    feature flags one by one for a compiler without the level names."""
    for flags in _ISA_FLAGS[name]:
        if _accepts(cc, flags):
            return list(flags)
    raise RuntimeError(f"{cc} cannot build for {name}")


def _warn_once(name: str, why: str, what: str = "kernel") -> None:
    """One warning per failing kernel; one in all when the cause is shared (no compiler)."""
    key = "*" if why.startswith(_NO_COMPILER) else name
    if key not in _warned:
        _warned.add(key)
        if what == "setting":
            warnings.warn(f"pointweave: C kernels: {why}", RuntimeWarning, stacklevel=3)
            return
        what = "C kernels" if key == "*" else f"C kernel {name!r}"
        warnings.warn(f"pointweave: {what} unavailable ({why}); using the PyTorch paths", RuntimeWarning,
                      stacklevel=3)


def load(name: str, source: str, signatures: dict[str, tuple], flags: tuple[str, ...] = ()) -> ctypes.CDLL | None:
    """The compiled library of ``source`` with ctypes ``signatures`` {function: (restype, argtypes)}, or None.

    ``flags``: extra compiler flags (e.g. ``-ffp-contract=off`` where the rounding must match numpy's).
    """
    if not enabled():
        return None
    with _lock:
        target = isa()
        if (name, target) in _loaded:
            return _loaded[(name, target)]
        lib = None
        try:
            lib = _build(name, source, list(flags), target)
            for fn, (restype, argtypes) in signatures.items():
                f = getattr(lib, fn)
                f.restype, f.argtypes = restype, argtypes
        except Exception as err:  # any failure: the PyTorch path, one warning line
            _warn_once(name, str(err).strip().splitlines()[-1][:200] if str(err).strip() else type(err).__name__)
            lib = None
        _loaded[(name, target)] = lib
        return lib


def _build(name: str, source: str, flags: list[str], target: str) -> ctypes.CDLL:
    cc = _compiler()
    if cc is None:
        raise RuntimeError(f"{_NO_COMPILER} (gcc/cc/clang) on PATH")
    arch = _arch_flags(cc, target)
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    cmd_flags = _FLAGS + flags + arch
    key = hashlib.sha256("\0".join([source, version, " ".join(cmd_flags)]).encode()).hexdigest()[:16]
    out = cache_dir() / f"{name}-{target}-{key}.so"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            src = Path(tmp) / f"{name}.c"
            src.write_text(source)
            lib = Path(tmp) / f"{name}.so"
            proc = subprocess.run([cc, *cmd_flags, str(src), "-o", str(lib), "-lm"], capture_output=True,
                                  text=True, timeout=300)
            if proc.returncode:
                raise RuntimeError(f"{cc} failed: {(proc.stderr or proc.stdout).strip()[-400:]}")
            os.replace(lib, out)
    return ctypes.CDLL(str(out))


_pool: ThreadPoolExecutor | None = None


def parallel_ranges(n: int, threads: int, fn: Callable[[int, int], None], min_items: int = 4096) -> None:
    """Call ``fn(start, stop)`` over ``range(n)`` split into ``threads`` slices (ctypes drops the GIL)."""
    global _pool
    threads = max(1, min(threads, n // max(1, min_items)))
    if threads <= 1:
        fn(0, n)
        return
    if _pool is None or _pool._max_workers < threads:
        _pool = ThreadPoolExecutor(max_workers=threads)
    step = -(-n // threads)
    futures = [_pool.submit(fn, s, min(n, s + step)) for s in range(0, n, step)]
    for f in futures:
        f.result()
