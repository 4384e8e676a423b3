"""Fused ray-to-point attention + retrieval for CPU inference (``fused_kernel.c``, built at first use).

The plain PyTorch path (:class:`~.attention.RayPointAttention`, :func:`~.retrieval.retrieve_context`)
stays the reference and the only path with autograd; this one computes the same values (to
float32 rounding, tested ≤ 1e-5) for a chunk of rays in one pass without the (rays × K ×
features) tensors, which is what the reference's time goes into: elementwise passes over the
γ(g), γ(h) tensors of each chunk.

Why C over ``torch.compile``: inductor on CPU was slower than this kernel after a first compile of
minutes, and compiles again for every new shape (K, the chunk tail, adaptive-K groups); the kernel
builds in about a second (:mod:`.kernels`, one build per instruction set) and numba would add a
dependency. The figures are in docs/results.md (``benchmarks/bench_speed.py``).
"""

from __future__ import annotations

import ctypes
import functools
import weakref
from pathlib import Path

import torch
from torch import Tensor

from . import kernels
from .attention import AttentionResult, RayPointAttention

__all__ = ["available", "fused_attention", "usable"]

_SOURCE_PATH = Path(__file__).with_name("fused_kernel.c")
_P = ctypes.c_void_p
_SIGS = {"fused_attend": (None, [ctypes.c_int64, ctypes.c_int64] + [_P] * 26)}
KMAX = 64  # the kernel's stack buffers; C = 32 and R = 8 (every preset's) are compiled in


def _lib():
    # no fused multiply-add: the retrieval's projection then rounds as the reference's does (with FMA the
    # colours moved by up to 5e-5 at image edges, for the same x_i)
    return kernels.load("fused_attend", _SOURCE_PATH.read_text(), _SIGS, flags=("-ffp-contract=off",))


def available() -> bool:
    return _lib() is not None


def _first_freq(pe) -> float | None:
    """ω_0 when the encoding's frequencies are consecutive doublings in float32 (what the kernel assumes)."""
    return _first_of(tuple(pe.freqs.float().tolist()))


@functools.lru_cache(maxsize=64)
def _first_of(freqs: tuple[float, ...]) -> float | None:
    # float32 values times powers of two are exact in Python floats: the same test as in float32 tensors
    # (checked on every call and chunk, so without a dozen tensor ops each time)
    if not freqs or any(f != freqs[0] * 2.0 ** k for k, f in enumerate(freqs)):
        return None
    return freqs[0]


def usable(attention: RayPointAttention, *tensors: Tensor, K: int) -> bool:
    """True when the fused kernel may replace the reference for this call (CPU, no autograd, sizes it handles)."""
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    if any(t.device.type != "cpu" for t in tensors) or not 1 <= K <= KMAX:
        return False
    if attention.bg_value.numel() != 32 or attention.rank != 8:
        return False
    if any(_first_freq(pe) is None for pe in (attention.pe_len, attention.pe_off, attention.pe_dir)):
        return False
    return available()


_table_cache: tuple | None = None


def _point_major(table: Tensor) -> Tensor:
    """``(R+1, Mt, C)`` -> ``(Mt, R+1, C)`` contiguous, so a candidate's [b_j; A_jᵀ] is one run of memory
    (the gathers from the (R+1)-strided layout were 35 % of the kernel's time, perf). Cached for the
    render's chunks: the table is built once per frame and not changed.

    The cache is keyed by the table object itself (a weak reference: the cache keeps no table alive), never
    by its address: a new frame's table of the same shape often lands where the last one was freed, and an
    address key then serves the previous point set's table, and a render depends on what ran before it."""
    global _table_cache
    version = None if table.is_inference() else table._version
    if _table_cache is not None:
        ref, cached_version, major = _table_cache
        if ref() is table and cached_version == version:
            return major
    _table_cache = None  # free the old copy before making the new one (1080p peak memory)
    major = table.detach().float().transpose(0, 1).contiguous()
    _table_cache = (weakref.ref(table), version, major)
    return major


def _c(t: Tensor, dtype=torch.float32) -> Tensor:
    return t.detach().to(dtype).contiguous()


def fused_attention(attention: RayPointAttention, origins: Tensor, dirs: Tensor, ex: Tensor, ey: Tensor, idx: Tensor,
                    valid: Tensor, positions: Tensor, normals: Tensor, table: Tensor,
                    retrieval: dict | None = None) -> tuple[AttentionResult, Tensor | None]:
    """:meth:`RayPointAttention.forward` (same arguments, same :class:`AttentionResult`) and, with
    ``retrieval`` = ``{"images", "cameras", "log_depths", "views", "clip"}`` (the arguments of
    :func:`~.retrieval.retrieve_context`), W ``(B, n, 5·V_c)`` at x_i = o_i + d̂_i d_i; else None."""
    lib = _lib()
    B, n, K = idx.shape
    M = positions.shape[1]
    C, R = attention.bg_value.numel(), attention.rank
    Mt = table.shape[1]
    table = _point_major(table)
    o, d, ex_, ey_ = (_c(v).reshape(B * n, 3) for v in (origins, dirs, ex, ey))
    idx_ = _c(idx, torch.int64)
    valid_ = _c(valid, torch.uint8)
    pos, nrm = _c(positions), _c(normals)
    wf = _c(attention.f_theta.weight)
    Wu, bu = _c(attention.u_theta.weight), _c(attention.u_theta.bias)
    bgv = _c(attention.bg_value)
    N = B * n
    z = torch.empty(B, n, C)
    cues = torch.empty(B, n, 5)
    alpha = torch.empty(B, n, K)
    alpha_bg = torch.empty(B, n)
    count = torch.empty(B, n, dtype=torch.int64)
    if retrieval is not None:
        images = _c(retrieval["images"])
        V, H, W = images.shape[1], images.shape[-2], images.shape[-1]
        logd = _c(retrieval["log_depths"])
        cams = retrieval["cameras"]
        camK, camW = _c(cams.K), _c(cams.w2c)
        views = torch.tensor(retrieval["views"], dtype=torch.int64)
        wmap = torch.empty(B, n, 5 * len(views))
        clip = float(retrieval["clip"])
        ramp_px = float(retrieval.get("ramp", 0.0)) * min(H, W)
    else:
        images = logd = camK = camW = torch.zeros(1)
        views = torch.zeros(1, dtype=torch.int64)
        V, H, W, clip, ramp_px = 1, 1, 1, 0.0, 0.0
        wmap = torch.zeros(1)
    ints = torch.tensor([B, n, K, C, R, M, Mt, attention.pe_len.num_freqs, attention.pe_off.num_freqs,
                         attention.pe_dir.num_freqs, len(views) if retrieval is not None else 0, H, W,
                         int(retrieval is not None), V], dtype=torch.int64)
    fl = torch.tensor([_first_freq(attention.pe_len), _first_freq(attention.pe_off), _first_freq(attention.pe_dir),
                       float(attention.f_theta.bias.detach()[0]), float(attention.bg_score.detach()),
                       attention.cfg.weight_eps, clip, 1e-6, ramp_px], dtype=torch.float32)
    ptrs = [t.data_ptr() for t in (ints, fl, o, d, ex_, ey_, idx_, valid_, pos, nrm, table, wf, Wu, bu, bgv, images,
                                   logd, camK, camW, views, z, cues, alpha, alpha_bg, count, wmap)]

    def run(s: int, e: int) -> None:
        lib.fused_attend(s, e, *ptrs)

    kernels.parallel_ranges(N, torch.get_num_threads(), run, min_items=1024)
    res = AttentionResult(z=z, depth=cues[..., 0], mass=cues[..., 1], entropy=cues[..., 2], gap=cues[..., 3],
                          perp=cues[..., 4], alpha=alpha, alpha_bg=alpha_bg, count=count)
    return res, (wmap if retrieval is not None else None)
