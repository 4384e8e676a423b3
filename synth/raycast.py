"""Analytic ray casting of boxes (rooms, furniture, slabs), capped cylinders and spheres in torch.

Every ray is tested against every primitive at once (rays x primitives tensors); only the
closest hit is then shaded. Ray directions have camera-frame z = 1, so the hit parameter ``t``
is the z-depth directly. Our own code because no installed library ray-casts analytic
primitives on the CPU in batch (open3d's RaycastingScene takes triangle meshes and has no
texture coordinates); the closed forms here are exact, so GT depth has no mesh error.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["Primitives", "Materials", "Lights", "Hits", "cast", "shade", "sample_albedo"]

_EPS = 1e-4
_INF = float("inf")


@dataclass
class Primitives:
    """Scene geometry in world units; each primitive has its own rigid local frame.

    ``rot`` columns are the local axes in world coordinates, so ``local = (x - center) @ rot``.
    Boxes: ``half`` ``(Nb, 3)`` half extents; ``box_inside`` ``(Nb,)`` bool for a room seen from
    within; ``box_mat`` ``(Nb, 6)`` material per face (-x, +x, -y, +y, -z, +z).
    Cylinders (axis = local y): ``cyl_radius`` ``(Nc,)``, ``cyl_half`` ``(Nc,)`` half height,
    ``cyl_mat`` ``(Nc, 3)`` (side, bottom, top). Spheres: ``sph_radius`` ``(Ns,)``, ``sph_mat`` ``(Ns,)``.
    """

    box_center: Tensor
    box_rot: Tensor
    box_half: Tensor
    box_inside: Tensor
    box_mat: Tensor
    cyl_center: Tensor
    cyl_rot: Tensor
    cyl_radius: Tensor
    cyl_half: Tensor
    cyl_mat: Tensor
    sph_center: Tensor
    sph_rot: Tensor
    sph_radius: Tensor
    sph_mat: Tensor


@dataclass
class Materials:
    """Per material: texture slot ``tex`` ``(M,)`` long (index into the sample's atlas), texture
    repeat length ``uv_scale`` ``(M,)`` (world units), ``uv_offset`` ``(M, 2)``, ``uv_angle`` ``(M,)``,
    colour matrix ``colour`` ``(M, 3, 3)``, ``specular`` ``(M,)`` strength, ``shininess`` ``(M,)``."""

    tex: Tensor
    uv_scale: Tensor
    uv_offset: Tensor
    uv_angle: Tensor
    colour: Tensor
    specular: Tensor
    shininess: Tensor


@dataclass
class Lights:
    """Point lights ``point_pos`` ``(L, 3)``, ``point_rgb`` ``(L, 3)``; directional lights ``dir_dir``
    ``(D, 3)`` (unit, pointing from the light), ``dir_rgb`` ``(D, 3)``; ``ambient`` ``(3,)``."""

    point_pos: Tensor
    point_rgb: Tensor
    dir_dir: Tensor
    dir_rgb: Tensor
    ambient: Tensor


@dataclass
class Hits:
    """Closest hits of ``R`` rays: ``t`` ``(R,)`` z-depth (inf on a miss), and for hits only
    (``mask`` ``(R,)``): ``normal`` ``(R, 3)`` world, facing the ray, ``uv`` ``(R, 2)`` surface
    coordinates in world units, ``material`` ``(R,)`` long."""

    t: Tensor
    mask: Tensor
    normal: Tensor
    uv: Tensor
    material: Tensor


def _safe_inverse(d: Tensor) -> Tensor:
    return 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)


def _to_local(origins: Tensor, dirs: Tensor, center: Tensor, rot: Tensor) -> tuple[Tensor, Tensor]:
    """Rays into ``P`` local frames -> origins ``(R, P, 3)`` (``(1, P, 3)`` for one shared origin
    ``(3,)``, a pinhole camera: half the work) and directions ``(R, P, 3)``."""
    if origins.ndim == 1:
        o = ((origins - center)[:, None, :] @ rot)[:, 0][None]
    else:
        o = torch.einsum("ri,pij->rpj", origins, rot) - torch.einsum("pi,pij->pj", center, rot)
    d = torch.einsum("ri,pij->rpj", dirs, rot)
    return o, d


def _pick(local: Tensor, rows: Tensor, k: Tensor) -> Tensor:
    """Entries ``(rows, k)`` of ``(R, P, 3)``, or of a shared ``(1, P, 3)``."""
    return local[0, k] if local.shape[0] == 1 else local[rows, k]


def _box_t(o: Tensor, d: Tensor, half: Tensor, inside: Tensor) -> Tensor:
    inv = _safe_inverse(d)
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    t_near = torch.minimum(t1, t2).amax(-1)
    t_far = torch.maximum(t1, t2).amin(-1)
    hit = t_far >= torch.clamp(t_near, min=_EPS)
    t = torch.where(inside | (t_near <= _EPS), t_far, t_near)
    return torch.where(hit, t, torch.full_like(t, _INF))


def _cyl_t(o: Tensor, d: Tensor, radius: Tensor, half: Tensor) -> tuple[Tensor, Tensor]:
    """Closest positive hit ``(R, P)`` and which part was hit (0 side, 1 bottom, 2 top)."""
    a = d[..., 0] ** 2 + d[..., 2] ** 2
    b = 2 * (o[..., 0] * d[..., 0] + o[..., 2] * d[..., 2])
    c = o[..., 0] ** 2 + o[..., 2] ** 2 - radius ** 2
    disc = b * b - 4 * a * c
    root = torch.sqrt(torch.clamp(disc, min=0))
    a_safe = torch.clamp(a, min=1e-12)
    cands = []
    for sign in (-1.0, 1.0):
        t = (-b + sign * root) / (2 * a_safe)
        y = o[..., 1] + t * d[..., 1]
        ok = (disc >= 0) & (a > 1e-12) & (t > _EPS) & (y.abs() <= half)
        cands.append(torch.where(ok, t, torch.full_like(t, _INF)))
    side = torch.minimum(cands[0], cands[1])
    inv_dy = _safe_inverse(d[..., 1])
    caps = []
    for sign in (-1.0, 1.0):
        t = (sign * half - o[..., 1]) * inv_dy
        x = o[..., 0] + t * d[..., 0]
        z = o[..., 2] + t * d[..., 2]
        ok = (t > _EPS) & (x * x + z * z <= radius ** 2)
        caps.append(torch.where(ok, t, torch.full_like(t, _INF)))
    stacked = torch.stack([side, caps[0], caps[1]], -1)
    t, part = stacked.min(-1)
    return t, part


def _sphere_t(o: Tensor, d: Tensor, radius: Tensor) -> Tensor:
    a = (d * d).sum(-1)
    b = 2 * (o * d).sum(-1)
    c = (o * o).sum(-1) - radius ** 2
    disc = b * b - 4 * a * c
    root = torch.sqrt(torch.clamp(disc, min=0))
    t0 = (-b - root) / (2 * a)
    t1 = (-b + root) / (2 * a)
    t = torch.where(t0 > _EPS, t0, t1)
    return torch.where((disc >= 0) & (t > _EPS), t, torch.full_like(t, _INF))


def cast(origins: Tensor, dirs: Tensor, prims: Primitives) -> Hits:
    """Closest hits of rays ``origins`` ``(R, 3)`` or one shared origin ``(3,)``, ``dirs`` ``(R, 3)``
    (camera z = 1), with ``prims``."""
    R = dirs.shape[0]
    nb, nc, ns = prims.box_center.shape[0], prims.cyl_center.shape[0], prims.sph_center.shape[0]
    ts = []
    if nb:
        ob, db = _to_local(origins, dirs, prims.box_center, prims.box_rot)
        ts.append(_box_t(ob, db, prims.box_half, prims.box_inside))
    if nc:
        oc, dc = _to_local(origins, dirs, prims.cyl_center, prims.cyl_rot)
        t_cyl, cyl_part = _cyl_t(oc, dc, prims.cyl_radius, prims.cyl_half)
        ts.append(t_cyl)
    if ns:
        os_, ds = _to_local(origins, dirs, prims.sph_center, prims.sph_rot)
        ts.append(_sphere_t(os_, ds, prims.sph_radius))
    t_all = torch.cat(ts, -1) if ts else torch.full((R, 1), _INF)
    t, winner = t_all.min(-1)
    mask = torch.isfinite(t)
    normal = torch.zeros(R, 3)
    uv = torch.zeros(R, 2)
    material = torch.zeros(R, dtype=torch.long)
    rows = torch.arange(R)

    sel = mask & (winner < nb)
    if sel.any():
        k = winner[sel]
        p = _pick(ob, rows[sel], k) + t[sel, None] * db[rows[sel], k]
        ratio = p.abs() / prims.box_half[k]
        axis = ratio.argmax(-1)
        sign = torch.sign(p.gather(1, axis[:, None])).squeeze(1)
        n_local = F.one_hot(axis, 3).float() * sign[:, None]
        n_world = torch.einsum("rj,rij->ri", n_local, prims.box_rot[k])
        face = axis * 2 + (sign > 0).long()
        # The two in-plane local coordinates, in a fixed order per face axis.
        u_axis = torch.tensor([2, 0, 0])[axis]
        v_axis = torch.tensor([1, 2, 1])[axis]
        normal[sel] = n_world
        uv[sel] = torch.stack([p.gather(1, u_axis[:, None]).squeeze(1) * torch.where(sign > 0, 1.0, -1.0),
                               -p.gather(1, v_axis[:, None]).squeeze(1)], -1)
        material[sel] = prims.box_mat[k, face]

    sel = mask & (winner >= nb) & (winner < nb + nc)
    if sel.any():
        k = winner[sel] - nb
        p = _pick(oc, rows[sel], k) + t[sel, None] * dc[rows[sel], k]
        part = cyl_part[rows[sel], k]
        radial = torch.stack([p[:, 0], torch.zeros_like(p[:, 0]), p[:, 2]], -1)
        radial = radial / radial.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        cap_n = torch.tensor([0.0, 1.0, 0.0]).expand_as(radial) * torch.where(part == 2, 1.0, -1.0)[:, None]
        n_local = torch.where((part == 0)[:, None], radial, cap_n)
        normal[sel] = torch.einsum("rj,rij->ri", n_local, prims.cyl_rot[k])
        angle = torch.atan2(p[:, 2], p[:, 0])
        side_uv = torch.stack([angle * prims.cyl_radius[k], -p[:, 1]], -1)
        cap_uv = p[:, [0, 2]]
        uv[sel] = torch.where((part == 0)[:, None], side_uv, cap_uv)
        material[sel] = prims.cyl_mat[k, part]

    sel = mask & (winner >= nb + nc)
    if sel.any():
        k = winner[sel] - nb - nc
        p = _pick(os_, rows[sel], k) + t[sel, None] * ds[rows[sel], k]
        n_local = p / p.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        normal[sel] = torch.einsum("rj,rij->ri", n_local, prims.sph_rot[k])
        r = prims.sph_radius[k]
        uv[sel] = torch.stack([torch.atan2(n_local[:, 2], n_local[:, 0]) * r,
                               -torch.asin(n_local[:, 1].clamp(-1, 1)) * r], -1)
        material[sel] = prims.sph_mat[k]

    # Normals face the viewer (a room's walls are seen from inside).
    flip = (normal * dirs).sum(-1) > 0
    normal = torch.where(flip[:, None], -normal, normal)
    return Hits(t, mask, normal, uv, material)


def sample_albedo(atlas: Tensor, grid: int, hits: Hits, mats: Materials) -> Tensor:
    """Texture colour ``(R, 3)`` for the hits from ``atlas`` ``(1, 3, grid*S, grid*S)``.

    Textures repeat (``frac`` of the uv); each tile's lookup stays 1.5 texels inside it so bilinear
    filtering never bleeds into the neighbouring tile.
    """
    m = hits.material
    angle = mats.uv_angle[m]
    cos, sin = torch.cos(angle), torch.sin(angle)
    u0, v0 = hits.uv[:, 0], hits.uv[:, 1]
    u = (cos * u0 - sin * v0) / mats.uv_scale[m] + mats.uv_offset[m, 0]
    v = (sin * u0 + cos * v0) / mats.uv_scale[m] + mats.uv_offset[m, 1]
    u, v = u - torch.floor(u), v - torch.floor(v)
    tile_px = atlas.shape[-1] / grid
    inset = 1.5 / tile_px
    u = inset + u * (1 - 2 * inset)
    v = inset + v * (1 - 2 * inset)
    slot = mats.tex[m]
    gx = ((slot % grid).float() + u) / grid * 2 - 1
    gy = ((slot // grid).float() + v) / grid * 2 - 1
    sample_grid = torch.stack([gx, gy], -1).view(1, 1, -1, 2)
    rgb = F.grid_sample(atlas, sample_grid, mode="bilinear", align_corners=False).view(3, -1).T
    return torch.einsum("rij,rj->ri", mats.colour[m], rgb).clamp(0, 1)


def shade(origins: Tensor, dirs: Tensor, hits: Hits, albedo: Tensor, mats: Materials, lights: Lights,
          background: Tensor) -> Tensor:
    """Lambert + Blinn-Phong shading ``(R, 3)``; misses get ``background`` ``(R, 3)``."""
    p = origins + hits.t.clamp(max=1e6)[:, None] * dirs
    n = hits.normal
    view = -dirs / dirs.norm(dim=-1, keepdim=True)
    m = hits.material
    spec_k = mats.specular[m][:, None]
    shin = mats.shininess[m][:, None]
    diffuse = lights.ambient.expand_as(albedo).clone()
    specular = torch.zeros_like(albedo)
    for pos, rgb in zip(lights.point_pos, lights.point_rgb, strict=True):
        to_light = pos - p
        dist2 = (to_light * to_light).sum(-1, keepdim=True)
        ldir = to_light / dist2.sqrt().clamp(min=1e-6)
        falloff = 1.0 / (1.0 + 0.15 * dist2)
        ndl = (n * ldir).sum(-1, keepdim=True).clamp(min=0)
        diffuse += rgb * ndl * falloff
        half = F.normalize(ldir + view, dim=-1)
        specular += rgb * falloff * (n * half).sum(-1, keepdim=True).clamp(min=0) ** shin * (ndl > 0)
    for direction, rgb in zip(lights.dir_dir, lights.dir_rgb, strict=True):
        ldir = -direction.expand_as(n)
        ndl = (n * ldir).sum(-1, keepdim=True).clamp(min=0)
        diffuse += rgb * ndl
        half = F.normalize(ldir + view, dim=-1)
        specular += rgb * (n * half).sum(-1, keepdim=True).clamp(min=0) ** shin * (ndl > 0)
    colour = albedo * diffuse + spec_k * specular
    return torch.where(hits.mask[:, None], colour, background)
