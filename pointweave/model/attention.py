"""§3.2 ray-to-point attention (eq. 1–2) and the five reliability cues of §3.3.

For a target ray r_i = (o_i, d_i) and its candidate points j ∈ N_i (from :mod:`.knn`):

* ray frame: origin o_i, depth axis d_i, e_x = normalize(d_i × up) (orthogonal to the
  camera's up direction up = −y_cam), e_y = d_i × e_x, so (e_x, e_y, d_i) has the camera's
  handedness (x right, y down, z forward at the image centre);
* point coordinates x_ij = (p_j − o_i)ᵀe_x, y_ij = (p_j − o_i)ᵀe_y, t_ij = d_iᵀ(p_j − o_i);
* eq. 1: g_ij = [x_ij, y_ij, t_ij − t⁰_i], h_ij = [d_i, x_ij e_x + y_ij e_y, n_jᵀd_i], where
  t⁰_i is the depth of the nearest (smallest t) valid candidate;
* eq. 2: s_ij = f_θ(γ(g_ij)), v_ij = b_j + A_j u_θ(γ(h_ij)),
  α_ij = exp s_ij / (exp s_i∅ + Σ_k exp s_ik), z_i = Σ_j α_ij v_ij + α_i∅ v_∅.

f_θ and u_θ are single linear layers. u_θ(γ(h_ij)) is evaluated as
``W_d γ(d_i) + W_o γ(offset_ij) + W_c γ(cos_ij) + bias`` with W split by columns: the exact
same linear map, but the d_i part is computed once per pixel instead of once per pair.

Everything here runs in float32 with autocast disabled (the geometry and the softmax are
the numerically delicate part); only the index selection (KNN) is non-differentiable.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import AttentionConfig

__all__ = [
    "PositionalEncoding",
    "RayPointAttention",
    "AttentionResult",
    "ray_frame",
    "weave",
    "aggregate_values",
    "aggregate_values_reference",
]


def _dot3(a: Tensor, b: Tensor) -> Tensor:
    """Σ_c a_c b_c over a leading axis of 3, written out (elementwise, so exactly row-local)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _safe_norm(x: Tensor, dim: int = -1, keepdim: bool = False, eps: float = 1e-20) -> Tensor:
    """‖x‖ with a finite gradient at 0 (sqrt of the clamped squared norm)."""
    return torch.sqrt((x * x).sum(dim, keepdim=keepdim).clamp_min(eps))


class PositionalEncoding(nn.Module):
    """γ(x) = [x, sin(ω_k x), cos(ω_k x)]_k per coordinate, ω_k = π·2^k, k = min_log2 … max_log2.

    Feature-first layout (the per-pair work runs on ``(features, pairs)`` tensors, whose
    concatenations and reductions are contiguous): ``(D, ...) -> (D · (1 + 2L), ...)`` ordered
    [x (D), sin (D × L, coordinate-major), cos (D × L)].
    """

    def __init__(self, min_log2: int, max_log2: int):
        super().__init__()
        freqs = math.pi * 2.0 ** torch.arange(min_log2, max_log2 + 1, dtype=torch.float32)
        self.register_buffer("freqs", freqs, persistent=False)

    @property
    def num_freqs(self) -> int:
        return int(self.freqs.numel())

    def out_dim(self, d: int) -> int:
        return d * (1 + 2 * self.num_freqs)

    def forward(self, x: Tensor, out: Tensor | None = None) -> Tensor:
        """γ(x); with ``out`` (a ``(D·(1+2L), ...)`` tensor, no autograd) the result is written into it.

        Writing in place skips the concatenation's copy (measured: the cats were ~20 % of the
        attention's time at K = 20 on CPU); the values are the same bit for bit.
        """
        rest = x.shape[1:]
        f = self.freqs.to(x.dtype).view(1, -1, *([1] * len(rest)))
        a = (x.unsqueeze(1) * f).reshape(-1, *rest)  # ω_k x_d, (D·L, ...)
        if out is None:
            return torch.cat([x, torch.sin(a), torch.cos(a)], dim=0)
        D, DL = x.shape[0], a.shape[0]
        if out.data_ptr() != x.data_ptr():
            out[:D].copy_(x)
        torch.sin(a, out=out[D:D + DL])
        torch.cos(a, out=out[D + DL:])
        return out


def ray_frame(dirs: Tensor, w2c: Tensor) -> tuple[Tensor, Tensor]:
    """Per-ray axes e_x, e_y ``(..., n, 3)`` for unit directions ``(..., n, 3)`` of camera ``w2c (..., 4, 4)``.

    e_x = normalize(d × up) with up = −(camera y axis in world) is orthogonal to the camera's
    up direction; e_y = d × e_x. A ray parallel to up (impossible for a pinhole camera, but
    handled) falls back to the camera's x axis projected off d.
    """
    R = w2c[..., :3, :3]
    up = -R[..., 1, :].unsqueeze(-2)  # (..., 1, 3)
    right = R[..., 0, :].unsqueeze(-2)
    ex = torch.cross(dirs, up.expand_as(dirs), dim=-1)
    n = _safe_norm(ex, keepdim=True)
    fallback = right - (right * dirs).sum(-1, keepdim=True) * dirs
    fallback = fallback / _safe_norm(fallback, keepdim=True)
    ex = torch.where(n > 1e-6, ex / n, fallback)
    ey = torch.cross(dirs, ex, dim=-1)
    return ex, ey


def aggregate_values_reference(alpha: Tensor, u: Tensor, idx: Tensor, base: Tensor, mats: Tensor) -> Tensor:
    """Σ_j α_ij (b_j + A_j u_ij), written exactly as eq. 2 (materializes v_ij; for tests).

    alpha ``(B, n, K)``, u ``(B, n, K, R)``, idx ``(B, n, K)``, base ``(B, M, C)``, mats ``(B, M, C, R)``.
    """
    B, n, K = idx.shape
    bidx = torch.arange(B, device=idx.device)[:, None, None]
    b = base[bidx, idx]  # (B, n, K, C)
    A = mats[bidx, idx]  # (B, n, K, C, R)
    v = b + (A @ u.unsqueeze(-1)).squeeze(-1)  # v_ij = b_j + A_j u_ij
    return (alpha.unsqueeze(-1) * v).sum(2)


def _csr_weights(w: Tensor, pidx: Tensor, num_table_points: int) -> Tensor:
    """CSR matrix S ``(n, (R+1)·M_tot)`` with row i holding w_ijr at column r·M_tot + j."""
    n, K, R1 = w.shape
    cols = (torch.arange(R1, device=w.device) * num_table_points).view(1, 1, R1) + pidx.unsqueeze(-1)
    crow = torch.arange(0, n + 1, device=w.device, dtype=torch.long) * (K * R1)
    return _csr(crow, cols.reshape(-1), w.reshape(-1), (n, R1 * num_table_points))


def _csr(crow: Tensor, cols: Tensor, values: Tensor, size: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta": the ops used here are stable
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(crow, cols, values, size=size, check_invariants=False)


class _SparseWeave(torch.autograd.Function):
    """out_i = Σ_(j,r) w_ijr T[r, j] as a CSR sparse-dense product, with a sparse backward.

    forward:  out = S T                      (S: n × (R+1)M, K(R+1) entries per row)
    backward: ∂w_ijr = g_i · T[r, j]         (sampled dense-dense product on S's pattern)
              ∂T = Sᵀ g                      (Sᵀ built in CSR by sorting the n·K pairs by point)
    """

    @staticmethod
    def forward(ctx, w: Tensor, table: Tensor, pidx: Tensor) -> Tensor:
        R1, Mt, C = table.shape
        S = _csr_weights(w, pidx, Mt)
        ctx.save_for_backward(w, table, pidx)
        ctx.S = S
        return torch.sparse.mm(S, table.reshape(R1 * Mt, C))

    @staticmethod
    def backward(ctx, g: Tensor):
        w, table, pidx = ctx.saved_tensors
        S = ctx.S
        R1, Mt, C = table.shape
        n, K, _ = w.shape
        g = g.contiguous()
        grad_w = grad_t = None
        if ctx.needs_input_grad[0]:
            flat_t = table.reshape(R1 * Mt, C)
            grad_w = torch.sparse.sampled_addmm(S, g, flat_t.t(), beta=0.0).values().reshape(n, K, R1)
        if ctx.needs_input_grad[1]:
            jp = pidx.reshape(-1)  # (P,) point of every pair
            P = jp.numel()
            order = torch.argsort(jp, stable=True)
            rows_i = torch.div(order, K, rounding_mode="floor")  # pixel of every sorted pair
            vals = w.reshape(P, R1)[order].t().contiguous().reshape(-1)  # (R+1)·P, r-major
            cols = rows_i.repeat(R1)
            counts = torch.bincount(jp, minlength=Mt)
            start = torch.cumsum(counts, 0) - counts
            crow = (torch.arange(R1, device=w.device).view(R1, 1) * P + start.view(1, Mt)).reshape(-1)
            crow = torch.cat([crow, crow.new_tensor([R1 * P])])
            St = _csr(crow, cols, vals, (R1 * Mt, n))
            grad_t = torch.sparse.mm(St, g).reshape(R1, Mt, C)
        return grad_w, grad_t, None


def weave(alpha: Tensor, u_t: Tensor, pidx: Tensor, table: Tensor) -> Tensor:
    """Σ_j α_ij (b_j + A_j u_ij) for n rays, without materializing v_ij.

    ``table`` ``(R + 1, M_tot, C)`` stacks T[0, j] = b_j and T[r, j] = A_j[:, r−1]. With
    w_ij = [α_ij, α_ij u_ij] ∈ R^{R+1}, Σ_j α_ij v_ij = Σ_j Σ_r w_ijr T[r, j]: a sparse
    (n × (R+1)M_tot) by dense ((R+1)M_tot × C) product, each row summed on its own (so the
    chunking of the pixels does not change the result).

    alpha ``(n, K)``, u_t ``(R, n, K)`` (feature-first), pidx ``(n, K)`` table indices, distinct within a
    row (the sampled product of the backward needs a pattern without repeats) -> ``(n, C)``.
    On devices without sparse CSR kernels: gather + batched matmul.
    """
    n, K = pidx.shape
    R1, Mt, C = table.shape
    if torch.is_grad_enabled():
        w = torch.cat([alpha.unsqueeze(0), alpha.unsqueeze(0) * u_t], dim=0)  # (R+1, n, K)
        w = w.permute(1, 2, 0).contiguous()  # (n, K, R+1), the CSR value order
    else:  # the same values, written straight into the CSR value order (one pass instead of three)
        w = alpha.new_empty(n, K, R1)
        w[..., 0] = alpha
        torch.mul(alpha.unsqueeze(-1), u_t.permute(1, 2, 0), out=w[..., 1:])
    if table.device.type in ("cpu", "cuda"):
        if torch.is_grad_enabled() and (w.requires_grad or table.requires_grad):
            return _SparseWeave.apply(w, table, pidx)
        return torch.sparse.mm(_csr_weights(w, pidx, Mt), table.reshape(R1 * Mt, C))
    g = F.embedding(pidx, table.permute(1, 0, 2).reshape(Mt, R1 * C)).reshape(n, K * R1, C)
    return torch.bmm(w.reshape(n, 1, K * R1), g).reshape(n, C)


def aggregate_values(alpha: Tensor, u: Tensor, idx: Tensor, table: Tensor) -> Tensor:
    """:func:`weave` in batch layout: alpha ``(B, n, K)``, u ``(B, n, K, R)``, idx ``(B, n, K)`` -> ``(B, n, C)``."""
    B, n, K = idx.shape
    u_t = u.reshape(B * n, K, -1).permute(2, 0, 1)
    return weave(alpha.reshape(B * n, K), u_t, idx.reshape(B * n, K), table).reshape(B, n, -1)


@dataclass
class AttentionResult:
    """Per-ray outputs for a chunk of n rays, each ``(B, n, ...)``.

    z: ``(B, n, C)`` the feature z_i (eq. 2). depth: d̂_i (§3.3). mass: Σ_j α_ij. entropy:
    −Σ α log α over the K candidates and the background. gap: α_(1) − α_(2) of the point
    weights. perp: ‖(x, y)‖ of the highest-weighted point. alpha: ``(B, n, K)``;
    alpha_bg: α_i∅; count: number of valid candidates.
    """

    z: Tensor
    depth: Tensor
    mass: Tensor
    entropy: Tensor
    gap: Tensor
    perp: Tensor
    alpha: Tensor
    alpha_bg: Tensor
    count: Tensor


class RayPointAttention(nn.Module):
    """f_θ, u_θ, γ and the learned background slot (score s_∅, value v_∅)."""

    def __init__(self, cfg: AttentionConfig, point_dim: int, rank: int):
        super().__init__()
        self.cfg = cfg
        self.rank = rank
        self.pe_len = PositionalEncoding(cfg.length_min_log2, cfg.length_max_log2)  # for g
        self.pe_off = PositionalEncoding(cfg.offset_min_log2, cfg.offset_max_log2)  # sideways offset in h
        self.pe_dir = PositionalEncoding(cfg.direction_min_log2, cfg.direction_max_log2)  # d_i and n_jᵀd_i
        self.dim_g = self.pe_len.out_dim(3)
        self.dim_d = self.pe_dir.out_dim(3)
        self.dim_o = self.pe_off.out_dim(3)
        self.dim_c = self.pe_dir.out_dim(1)
        self.f_theta = nn.Linear(self.dim_g, 1)  # s_ij = f_θ(γ(g_ij))
        self.u_theta = nn.Linear(self.dim_d + self.dim_o + self.dim_c, rank)  # u_θ(γ(h_ij)) ∈ R^R
        self.bg_score = nn.Parameter(torch.zeros(()))  # s_∅
        self.bg_value = nn.Parameter(torch.zeros(point_dim))  # v_∅
        with torch.no_grad():
            self.f_theta.weight.mul_(0.1)
            self.u_theta.weight.mul_(0.1)

    def forward(
        self,
        origins: Tensor,
        dirs: Tensor,
        ex: Tensor,
        ey: Tensor,
        idx: Tensor,
        valid: Tensor,
        positions: Tensor,
        normals: Tensor,
        table: Tensor,
    ) -> AttentionResult:
        """One chunk of rays: pair geometry (eq. 1) → scores and codes (eq. 2) → softmax → z_i → cues.

        Args:
            origins, dirs, ex, ey: ``(B, n, 3)`` ray origin o_i, direction d_i and frame axes.
            idx: ``(B, n, K)`` candidate indices into the M points (masked slots: any valid index).
            valid: ``(B, n, K)`` bool.
            positions: ``(B, M, 3)`` p_j; normals: ``(B, M, 3)`` n_j.
            table: ``(R+1, B·M + K, C)`` [b_j; A_jᵀ] (see :func:`weave`), then K zero rows
                (appended here if missing).
        """
        B, n, K = idx.shape
        with torch.autocast(device_type=origins.device.type, enabled=False):
            pairs = _pair_geometry(origins, dirs, ex, ey, idx, valid, positions, normals)
            g_feat, h_feat = self._encode(pairs)
            s = self._scores(g_feat)  # (N, K)
            u = self._codes(pairs.d, h_feat)  # (R, N, K)
            s, t, x, y = (v.view(B, n, K) for v in (s, pairs.t, pairs.x, pairs.y))
            valid = pairs.valid.view(B, n, K)
            # softmax over the candidates and the background slot
            s_bg = self.bg_score.float().expand(B, n, 1)
            logits = torch.cat([torch.where(valid, s, torch.full_like(s, -math.inf)), s_bg], dim=-1)
            logp = torch.log_softmax(logits, dim=-1)
            prob = logp.exp()
            alpha, alpha_bg = prob[..., :K], prob[..., K]  # α_ij, α_i∅
            z = self._aggregate(alpha, alpha_bg, u, pairs.gidx.view(B, n, K), valid, table, B * positions.shape[1])
            return _cues(z, alpha, alpha_bg, prob, logp, valid, t, x, y, self.cfg.weight_eps)

    def _encode(self, pairs: _Pairs) -> tuple[Tensor, Tensor]:
        """γ(g_ij) ``(dim_g, N, K)`` and γ of h_ij's per-pair parts ``(dim_o + dim_c, N, K)`` (eq. 1)."""
        x, y, t, t0 = pairs.x, pairs.y, pairs.t, pairs.t0
        N, K = x.shape
        if torch.is_grad_enabled():
            g_feat = self.pe_len(torch.stack([x, y, t - t0], dim=0))  # γ(g_ij), (dim_g, N, K)
            h_feat = torch.cat([self.pe_off(pairs.offset), self.pe_dir(pairs.cos)], dim=0)
        else:  # inference: the same values, written in place (no concatenation copies)
            g_feat = x.new_empty(self.dim_g, N, K)
            torch.stack([x, y, t - t0], dim=0, out=g_feat[:3])
            self.pe_len(g_feat[:3], out=g_feat)
            h_feat = x.new_empty(self.dim_o + self.dim_c, N, K)
            self.pe_off(pairs.offset, out=h_feat[:self.dim_o])
            self.pe_dir(pairs.cos, out=h_feat[self.dim_o:])
        return g_feat, h_feat

    def _scores(self, g_feat: Tensor) -> Tensor:
        """eq. 2: s_ij = f_θ(γ(g_ij)), ``(N, K)``."""
        _, N, K = g_feat.shape
        # The weight row gets a zero row appended: a one-row product runs as a GEMV, whose rounding
        # depends on the number of pairs (and so on the chunking); the two-row GEMM's does not
        wf = torch.cat([self.f_theta.weight, torch.zeros_like(self.f_theta.weight)], dim=0)
        return (wf @ g_feat.reshape(-1, N * K))[0].view(N, K) + self.f_theta.bias[0]

    def _codes(self, d: Tensor, h_feat: Tensor) -> Tensor:
        """u_ij = u_θ(γ(h_ij)), ``(R, N, K)``, for ray directions ``d`` ``(3, N)`` and the pair parts of γ(h_ij).

        u_θ(γ(h_ij)) = W γ(h_ij) + c with W split by columns [W_d | W_o | W_c]: the d_i part once per ray.
        """
        _, N, K = h_feat.shape
        W = self.u_theta.weight
        Wd, Wo, Wc = W.split([self.dim_d, self.dim_o, self.dim_c], dim=1)
        u_pix = Wd @ self.pe_dir(d) + self.u_theta.bias.view(-1, 1)  # (R, N)
        h_feat = h_feat.reshape(-1, N * K)
        u = torch.cat([Wo, Wc], dim=1) @ h_feat  # (R, N·K)
        return u.view(-1, N, K) + u_pix.unsqueeze(-1)

    def _aggregate(self, alpha: Tensor, alpha_bg: Tensor, u: Tensor, gidx: Tensor, valid: Tensor, table: Tensor,
                   num_points: int) -> Tensor:
        """z_i = Σ_j α_ij v_ij + α_i∅ v_∅, ``(B, n, C)``; ``gidx`` ``(B, n, K)`` global point indices b·M + j."""
        B, n, K = gidx.shape
        N = B * n
        # masked slots point at K zero rows appended to the table (distinct per slot, so no row of the
        # sparse matrix repeats a column)
        dummy = num_points + torch.arange(K, device=gidx.device).view(1, 1, K)
        table = table.float()
        if table.shape[1] < num_points + K:
            table = torch.cat([table, table.new_zeros(table.shape[0], num_points + K - table.shape[1],
                                                      table.shape[2])], dim=1)
        pidx = torch.where(valid, gidx, dummy).reshape(N, K)
        z = weave(alpha.reshape(N, K), u, pidx, table).view(B, n, -1)
        return z + alpha_bg.unsqueeze(-1) * self.bg_value.float()


@dataclass
class _Pairs:
    """The geometry of N = B·n rays against their K candidates, feature-first (eq. 1).

    d: ``(3, N)`` the ray directions d_i; x, y, t: ``(N, K)`` the candidate's coordinates in the ray frame;
    t0: ``(N, 1)`` t⁰_i; offset: ``(3, N, K)`` x e_x + y e_y; cos: ``(1, N, K)`` n_jᵀ d_i; valid: ``(N, K)``;
    gidx: ``(N·K,)`` global point index b·M + j.
    """

    d: Tensor
    x: Tensor
    y: Tensor
    t: Tensor
    t0: Tensor
    offset: Tensor
    cos: Tensor
    valid: Tensor
    gidx: Tensor


def _pair_geometry(origins: Tensor, dirs: Tensor, ex: Tensor, ey: Tensor, idx: Tensor, valid: Tensor,
                   positions: Tensor, normals: Tensor) -> _Pairs:
    """eq. 1's x_ij, y_ij, t_ij, t⁰_i, offset and cosine for rays ``(B, n, 3)`` and candidates ``idx``
    ``(B, n, K)`` of points ``(B, M, 3)``."""
    B, n, K = idx.shape
    M = positions.shape[1]
    N = B * n  # rays of the chunk
    # feature-first layout: (3, N) per ray, (3, N, K) per pair
    o, d, ex_, ey_ = (v.float().reshape(N, 3).t().contiguous() for v in (origins, dirs, ex, ey))
    gidx = (idx + (torch.arange(B, device=idx.device) * M).view(B, 1, 1)).reshape(-1)  # b·M + j
    # masked slots point at a real point (finite geometry); the softmax removes them
    p = positions.float().reshape(B * M, 3).index_select(0, gidx).t().contiguous().view(3, N, K)  # p_j
    nj = normals.float().reshape(B * M, 3).index_select(0, gidx).t().contiguous().view(3, N, K)  # n_j
    valid = valid.reshape(N, K)
    rel = p - o.unsqueeze(-1)  # p_j − o_i
    x = _dot3(rel, ex_.unsqueeze(-1))  # x_ij = (p_j − o_i)ᵀ e_x       (N, K)
    y = _dot3(rel, ey_.unsqueeze(-1))  # y_ij = (p_j − o_i)ᵀ e_y
    t = _dot3(rel, d.unsqueeze(-1))  # t_ij = d_iᵀ (p_j − o_i)
    # t⁰_i: depth of the nearest valid candidate in front of the camera
    big = torch.finfo(t.dtype).max
    t0 = torch.where(valid, t, torch.full_like(t, big)).min(-1, keepdim=True).values
    t0 = torch.where(valid.any(-1, keepdim=True), t0, torch.zeros_like(t0))
    # eq. 1: g_ij = [x, y, t − t⁰],  h_ij = [d_i, x e_x + y e_y, n_jᵀ d_i]
    offset = x.unsqueeze(0) * ex_.unsqueeze(-1) + y.unsqueeze(0) * ey_.unsqueeze(-1)  # (3, N, K)
    cos = _dot3(nj, d.unsqueeze(-1)).unsqueeze(0)  # n_jᵀ d_i, (1, N, K)
    return _Pairs(d=d, x=x, y=y, t=t, t0=t0, offset=offset, cos=cos, valid=valid, gidx=gidx)


def _cues(z: Tensor, alpha: Tensor, alpha_bg: Tensor, prob: Tensor, logp: Tensor, valid: Tensor, t: Tensor,
          x: Tensor, y: Tensor, weight_eps: float) -> AttentionResult:
    """§3.3: d̂_i = Σ α_ij t_ij / (Σ α_ij + ε), the entropy over K + 1 slots, the gap of the two largest point
    weights and the perpendicular distance of the heaviest point; every input ``(B, n, K)`` (+1 for prob/logp)."""
    K = alpha.shape[-1]
    mass = alpha.sum(-1)
    depth = (alpha * t).sum(-1) / (mass + weight_eps)
    full_valid = torch.cat([valid, torch.ones_like(valid[..., :1])], dim=-1)
    safe_logp = torch.where(full_valid, logp, torch.zeros_like(logp))
    entropy = -(prob * safe_logp).sum(-1)
    if K >= 2:
        top2 = torch.topk(alpha, 2, dim=-1).values
        gap = top2[..., 0] - top2[..., 1]
    else:
        gap = alpha[..., 0]
    top = alpha.argmax(-1, keepdim=True)
    r = torch.sqrt((x * x + y * y).clamp_min(1e-20))
    perp = torch.gather(r, -1, top).squeeze(-1)
    any_valid = valid.any(-1)
    perp = torch.where(any_valid, perp, torch.zeros_like(perp))
    return AttentionResult(z=z, depth=depth, mass=mass, entropy=entropy, gap=gap, perp=perp,
                           alpha=alpha, alpha_bg=alpha_bg, count=valid.sum(-1))
