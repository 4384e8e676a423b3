"""The project's own multi-view scene generator: training data and the demo's photos.

A sample is a handful of posed views of one random scene, rendered by analytic ray casting
(:mod:`synth.raycast`) with GT z-depth. Scenes and capture regimes are chosen to cover what
real posed photos look like (calibration.md lists what a model trained on narrower data got
wrong):

- ``walk``: RealEstate10K-like walks through a furnished room (forward/sideways motion, small
  rotations, context views with a gap and targets between them, anchors.md §2.4);
- ``orbit``: object-centric rings around an object (on a dark or plain backdrop, on a table,
  or in a room), from neighbours of a dense ring to wide pairs (Middlebury, DTU);
- ``turntable``: the object turns in front of a fixed camera and lights: the camera rings it
  while the lights move with the camera, on a plain or dark backdrop;
- ``forward``: forward-facing captures across a room, small baselines (LLFF).

Fields of view span ``fov_range_deg`` log-uniformly; each sample gets its own world scale;
views get exposure / white-balance drift, noise, blur, vignetting and JPEG. Everything is a
pure function of the seed.

Speed (``scripts/bench_data.py``, one thread, 3-view samples, 2x2 supersampling): about 0.05-0.07 s
at 64², 0.2 s at 128², 0.9 s at 256² on this 2-core machine when it is quiet, 2-5x more when
other jobs compete. Reading a pre-generated pool (``pipelines.training.data.build_pool``) is ~40x faster
than generating, so training here should read a pool.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pointweave.atomic import atomic_dir
from pointweave.images import save_image
from pointweave.scene import Scene, View

from .cameras import intrinsics_from_fov, look_at, roll_pitch_yaw, sample_fov, view_parameters
from .photometric import PhotometricConfig, apply_photometric, capture_vignette
from .raycast import Lights, Materials, Primitives, cast, sample_albedo, shade
from .textures import KINDS, TextureBank, texture_bank

__all__ = ["ProceduralConfig", "Sample", "REGIMES", "generate_sample", "write_photo_folder", "write_scene",
           "photo_folder_cameras", "near_far_from_depth", "PhotometricConfig"]

REGIMES = ("walk", "orbit", "turntable", "forward")
_ATLAS_GRID = 4  # up to 16 distinct textures per sample
_RAY_CHUNK = 16384
_NO_PHOTOMETRIC = PhotometricConfig(0.0, 0.0, 0.0, 0.0, 0.0, None, 0.0)


@dataclass
class ProceduralConfig:
    """What the generator draws from. Sizes are ``(H, W)`` pixels; angles in degrees."""

    size: tuple[int, int] = (64, 64)
    num_context: int = 2
    num_target: int = 1
    regime_weights: dict[str, float] = field(
        default_factory=lambda: {"walk": 0.35, "orbit": 0.25, "turntable": 0.15, "forward": 0.25})
    fov_range_deg: tuple[float, float] = (10.0, 100.0)   # horizontal, log-uniform
    principal_jitter: float = 0.03                       # principal point offset, fraction of size
    walk_baseline_m: tuple[float, float] = (0.1, 1.6)    # context gap of a walk (rooms are 3-10 m)
    orbit_span_deg: tuple[float, float] = (3.0, 70.0)    # ring angle between first and last context
    forward_baseline: tuple[float, float] = (0.02, 0.15)  # fraction of the distance to the far wall
    target_extrapolation: float = 0.0                    # targets beyond the context span (path units)
    world_scale: tuple[float, float] = (0.3, 3.0)        # log-uniform similarity of each sample
    supersample: int = 2                                 # rays per pixel side (anti-aliasing)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)
    specular_probability: float = 0.35
    texture_seed: int = 0

    def __post_init__(self) -> None:
        unknown = set(self.regime_weights) - set(REGIMES)
        if unknown:
            raise ValueError(f"unknown regimes {sorted(unknown)}; choose from {REGIMES}")
        if sum(self.regime_weights.values()) <= 0:
            raise ValueError("regime_weights must have a positive total")
        if self.num_context < 1 or self.num_target < 0:
            raise ValueError("need num_context >= 1 and num_target >= 0")
        lo, hi = self.fov_range_deg
        if not 1.0 <= lo <= hi < 170.0:
            raise ValueError(f"fov_range_deg must satisfy 1 <= lo <= hi < 170, got {self.fov_range_deg}")


@dataclass
class Sample:
    """Views of one scene in capture order.

    Attributes:
        images: ``(N, 3, H, W)`` float32 RGB in [0, 1] (8-bit values, like photos).
        depth: ``(N, H, W)`` float32 z-depth; 0 where a ray sees no surface (a backdrop).
        K: ``(N, 3, 3)`` float32 pixel intrinsics.
        w2c: ``(N, 4, 4)`` float64 OpenCV world-to-camera.
        near, far: ``(N,)`` float32 per-view depth bounds (bracket every valid depth).
        context_idx, target_idx: view indices (context first-to-last spans the gap).
        regime: one of :data:`REGIMES`.
        seed: the seed it was made from.
    """

    images: Tensor
    depth: Tensor
    K: Tensor
    w2c: Tensor
    near: Tensor
    far: Tensor
    context_idx: list[int]
    target_idx: list[int]
    regime: str
    seed: int = -1

    def to_dict(self) -> dict:
        """Tensors and plain types only, for ``torch.save`` / ``torch.load(weights_only=True)``;
        images are stored as uint8 (lossless: they hold 8-bit values)."""
        return {"images_u8": (self.images * 255).round().to(torch.uint8), "depth": self.depth, "K": self.K,
                "w2c": self.w2c, "near": self.near, "far": self.far, "context_idx": list(self.context_idx),
                "target_idx": list(self.target_idx), "regime": self.regime, "seed": int(self.seed)}

    @classmethod
    def from_dict(cls, data: dict) -> Sample:
        return cls(data["images_u8"].float() / 255, data["depth"], data["K"], data["w2c"], data["near"],
                   data["far"], list(data["context_idx"]), list(data["target_idx"]), data["regime"],
                   int(data["seed"]))


# --------------------------------------------------------------------------- scene building
def _rot_y(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class _SceneBuilder:
    """Collects primitives and materials; picks textures from the bank into a per-sample atlas."""

    def __init__(self, rng: np.random.Generator, bank: TextureBank, specular_probability: float,
                 kind_weights: dict[str, float] | None = None, scale_boost: float = 1.0,
                 kind_bias: dict[str, float] | None = None) -> None:
        self.rng = rng
        self.scale_boost = scale_boost
        self.kind_bias = kind_bias or {}
        self.bank = bank
        self.specular_probability = specular_probability
        self.kind_weights = kind_weights or {"photo": 0.33, "text": 0.14, "pattern": 0.22, "noise": 0.21,
                                             "plain": 0.1}
        self.slots: list[int] = []
        self.materials: list[dict] = []
        self.boxes: list[tuple] = []
        self.cylinders: list[tuple] = []
        self.spheres: list[tuple] = []

    def material(self, kinds: dict[str, float] | None = None, scale: tuple[float, float] = (0.3, 2.0),
                 specular: bool | None = None) -> int:
        rng = self.rng
        weights = {k: w * self.kind_bias.get(k, 1.0) for k, w in (kinds or self.kind_weights).items()}
        if sum(weights.values()) <= 0:
            weights = self.kind_weights
        names = [k for k in weights if len(self.bank.of_kind(k)) and weights[k] > 0]
        probs = np.array([weights[k] for k in names], float)
        kind = names[rng.choice(len(names), p=probs / probs.sum())]
        if len(self.slots) < _ATLAS_GRID ** 2:
            self.slots.append(int(rng.choice(self.bank.of_kind(kind))))
            slot = len(self.slots) - 1
        else:  # atlas full: reuse a texture, recoloured and scaled differently below
            slot = int(rng.integers(len(self.slots)))
        gains = np.exp(rng.normal(0, 0.2, 3))
        colour = np.diag(gains)
        if kind != "text" and rng.random() < 0.25:
            colour = colour[rng.permutation(3)]
        colour = colour * rng.uniform(0.6, 1.1)
        if specular is None:
            specular = rng.random() < self.specular_probability
        if kind == "text":  # fine print: a 256-px page spans 0.15-1 m, so glyphs are mm to cm
            scale = (0.15, 1.0)
        self.materials.append({
            "tex": slot,
            "uv_scale": self.scale_boost * math.exp(rng.uniform(math.log(scale[0]), math.log(scale[1]))),
            "uv_offset": rng.random(2), "uv_angle": rng.uniform(0, 2 * math.pi) if rng.random() < 0.3 else 0.0,
            "colour": colour, "specular": rng.uniform(0.1, 0.6) if specular else 0.0,
            "shininess": math.exp(rng.uniform(math.log(8), math.log(200)))})
        return len(self.materials) - 1

    def box(self, center, half, rot=None, mats=None, inside=False) -> None:
        mats = self.material() if mats is None else mats
        mats = [mats] * 6 if isinstance(mats, int) else list(mats)
        self.boxes.append((np.asarray(center, float), np.eye(3) if rot is None else rot,
                           np.asarray(half, float), inside, mats))

    def cylinder(self, center, radius, half, rot=None, side=None, cap=None) -> None:
        side = self.material() if side is None else side
        cap = self.material() if cap is None else cap
        self.cylinders.append((np.asarray(center, float), np.eye(3) if rot is None else rot, radius, half,
                               [side, cap, cap]))

    def sphere(self, center, radius, mat=None) -> None:
        mat = self.material() if mat is None else mat
        self.spheres.append((np.asarray(center, float), _random_rotation(self.rng), radius, mat))

    def build(self) -> tuple[Primitives, Materials, Tensor]:
        def stack(items, i, shape):
            if not items:
                return torch.zeros((0, *shape))
            return torch.tensor(np.stack([np.asarray(it[i], float) for it in items]), dtype=torch.float32)

        b, c, s = self.boxes, self.cylinders, self.spheres
        prims = Primitives(
            box_center=stack(b, 0, (3,)), box_rot=stack(b, 1, (3, 3)), box_half=stack(b, 2, (3,)),
            box_inside=torch.tensor([it[3] for it in b], dtype=torch.bool),
            box_mat=torch.tensor([it[4] for it in b], dtype=torch.long).reshape(-1, 6),
            cyl_center=stack(c, 0, (3,)), cyl_rot=stack(c, 1, (3, 3)), cyl_radius=stack(c, 2, ()),
            cyl_half=stack(c, 3, ()), cyl_mat=torch.tensor([it[4] for it in c], dtype=torch.long).reshape(-1, 3),
            sph_center=stack(s, 0, (3,)), sph_rot=stack(s, 1, (3, 3)), sph_radius=stack(s, 2, ()),
            sph_mat=torch.tensor([it[3] for it in s], dtype=torch.long))
        m = self.materials
        mats = Materials(
            tex=torch.tensor([x["tex"] for x in m], dtype=torch.long),
            uv_scale=torch.tensor([x["uv_scale"] for x in m], dtype=torch.float32),
            uv_offset=torch.tensor(np.stack([x["uv_offset"] for x in m]), dtype=torch.float32),
            uv_angle=torch.tensor([x["uv_angle"] for x in m], dtype=torch.float32),
            colour=torch.tensor(np.stack([x["colour"] for x in m]), dtype=torch.float32),
            specular=torch.tensor([x["specular"] for x in m], dtype=torch.float32),
            shininess=torch.tensor([x["shininess"] for x in m], dtype=torch.float32))
        S = self.bank.textures.shape[-1]
        atlas = torch.zeros(3, _ATLAS_GRID * S, _ATLAS_GRID * S, dtype=torch.uint8)
        for slot, index in enumerate(self.slots):
            r, col = divmod(slot, _ATLAS_GRID)
            atlas[:, r * S:(r + 1) * S, col * S:(col + 1) * S] = self.bank.textures[index]
        return prims, mats, atlas.unsqueeze(0).float() / 255


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance in the floor plane (x, z) from ``p`` to segment ``ab``."""
    p2, a2, b2 = p[[0, 2]], a[[0, 2]], b[[0, 2]]
    ab = b2 - a2
    t = np.clip(np.dot(p2 - a2, ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
    return float(np.linalg.norm(p2 - (a2 + t * ab)))


def _room(sb: _SceneBuilder, dims: np.ndarray, keep_clear: list[tuple[np.ndarray, np.ndarray]],
          clearance: float, num_objects: int, focus: np.ndarray | None = None) -> None:
    """A room ``[0, dims]`` (y up) with furniture kept ``clearance`` away from the camera segments.

    ``focus`` (x, z) biases furniture placement towards where the cameras look.
    """
    rng = sb.rng
    wall_kinds = {"photo": 0.3, "text": 0.25, "pattern": 0.2, "noise": 0.25}
    floor = sb.material({"photo": 0.3, "pattern": 0.4, "noise": 0.3}, scale=(0.5, 3.0))
    ceiling = sb.material({"noise": 0.6, "pattern": 0.2, "photo": 0.2}, scale=(1.0, 4.0), specular=False)
    walls = [sb.material(wall_kinds, scale=(0.4, 3.0)) for _ in range(4)]
    # faces: -x, +x, -y (floor), +y (ceiling), -z, +z
    sb.box(dims / 2, dims / 2, mats=[walls[0], walls[1], floor, ceiling, walls[2], walls[3]], inside=True)

    def free(center: np.ndarray, radius: float) -> bool:
        if np.any(center[[0, 2]] - radius < 0.05) or np.any(center[[0, 2]] + radius > dims[[0, 2]] - 0.05):
            return False
        return all(_segment_distance(center, a, b) > radius + clearance for a, b in keep_clear)

    placed = 0
    for _ in range(num_objects * 8):
        if placed >= num_objects:
            break
        kind = rng.choice(["cabinet", "table", "column", "ball", "picture", "shelf", "lamp", "stack"],
                          p=[0.18, 0.14, 0.1, 0.12, 0.2, 0.08, 0.08, 0.1])
        if kind in ("picture", "shelf"):
            wall = int(rng.integers(4))
            axis, side = (0, wall % 2) if wall < 2 else (2, wall % 2)
            along = 2 - axis
            w = rng.uniform(0.3, min(2.0, dims[along] * 0.5))
            h = rng.uniform(0.3, 1.5) if kind == "picture" else rng.uniform(0.03, 0.08)
            depth = rng.uniform(0.01, 0.04) if kind == "picture" else rng.uniform(0.2, 0.4)
            center = np.zeros(3)
            center[axis] = depth / 2 if side == 0 else dims[axis] - depth / 2
            center[along] = rng.uniform(w / 2 + 0.05, dims[along] - w / 2 - 0.05)
            center[1] = rng.uniform(0.5 + h / 2, dims[1] - h / 2 - 0.1)
            half = np.zeros(3)
            half[axis], half[along], half[1] = depth / 2, w / 2, h / 2
            if all(_segment_distance(center, a, b) > depth + clearance for a, b in keep_clear):
                front = sb.material({"photo": 0.6, "text": 0.4} if kind == "picture" else None)
                sb.box(center, half, mats=front)
                placed += 1
            continue
        radius = rng.uniform(0.15, 0.8)
        if focus is not None and rng.random() < 0.6:
            xz = focus + rng.normal(0, 0.8, 2)
        else:
            xz = rng.uniform([0, 0], dims[[0, 2]])
        base = np.array([xz[0], 0.0, xz[1]])
        if not free(base, radius):
            continue
        yaw = rng.uniform(0, 2 * math.pi)
        rot = _rot_y(yaw)
        if kind == "cabinet":
            h = rng.uniform(0.3, min(2.2, dims[1] - 0.2))
            half = np.array([radius * rng.uniform(0.5, 0.7), h / 2, radius * rng.uniform(0.3, 0.7)])
            sb.box(base + [0, h / 2, 0], half, rot, mats=[sb.material()] * 4 + [sb.material()] * 2)
        elif kind == "table":
            h = rng.uniform(0.4, 1.1)
            top = sb.material()
            legs = sb.material({"noise": 0.5, "pattern": 0.5})
            hx, hz = radius * 0.7, radius * rng.uniform(0.4, 0.7)
            sb.box(base + [0, h - 0.02, 0], [hx, 0.02 + rng.uniform(0, 0.03), hz], rot, mats=top)
            for sx in (-1, 1):
                for sz in (-1, 1):
                    leg = base + rot @ np.array([sx * (hx - 0.04), 0, sz * (hz - 0.04)])
                    sb.box(leg + [0, (h - 0.04) / 2, 0], [0.025, (h - 0.04) / 2, 0.025], rot, mats=legs)
            if rng.random() < 0.5:
                r = rng.uniform(0.5, 1.0) * max(min(hx, hz) * 0.6, 0.05)
                sb.sphere(base + [0, h + r, 0], r)
        elif kind == "column":
            h = rng.uniform(0.5, dims[1])
            r = radius * rng.uniform(0.3, 0.8)
            sb.cylinder(base + [0, h / 2, 0], r, h / 2, rot)
        elif kind == "ball":
            r = radius * rng.uniform(0.4, 1.0)
            sb.sphere(base + [0, r, 0], r)
        elif kind == "lamp":
            h = rng.uniform(0.8, 1.8)
            sb.cylinder(base + [0, h / 2, 0], 0.03, h / 2, rot)
            sb.sphere(base + [0, h + 0.12, 0], rng.uniform(0.1, 0.2), sb.material({"noise": 1.0}, specular=True))
        else:  # stack: box, then slab, then a small box or sphere on top
            y = 0.0
            for level in range(int(rng.integers(2, 4))):
                h = rng.uniform(0.1, 0.5) if level != 1 else rng.uniform(0.02, 0.06)
                s = radius * (1 - 0.25 * level)
                sb.box(base + [0, y + h / 2, 0], [s * 0.7, h / 2, s * 0.6], _rot_y(yaw + rng.uniform(-0.5, 0.5)))
                y += h
            sb.sphere(base + [0, y + radius * 0.25, 0], radius * 0.25)
        placed += 1


def _object(sb: _SceneBuilder, radius: float) -> float:
    """An object resting on y = 0 within ``radius`` of the y axis; returns its height.

    Styles: a stack of primitives, a temple-like colonnade (steps, a ring of columns, a roof),
    or a scatter of small objects (DTU-like). A third of objects are one plain, plaster-like
    material, where shading rather than texture shows the shape.
    """
    rng = sb.rng
    mono = sb.material({"plain": 1.0}) if rng.random() < 0.35 else None
    mat = (lambda: mono) if mono is not None else sb.material
    style = rng.choice(["stack", "colonnade", "scatter"], p=[0.45, 0.25, 0.3])
    if style == "colonnade":
        y = 0.0
        for step in range(int(rng.integers(1, 4))):
            h = radius * rng.uniform(0.04, 0.1)
            s = radius * (0.85 - 0.08 * step)
            sb.box([0, y + h / 2, 0], [s, h / 2, s * rng.uniform(0.6, 1.0)], mats=mat())
            y += h
        n = int(rng.integers(4, 11))
        ring = radius * rng.uniform(0.45, 0.65)
        col_h = radius * rng.uniform(0.6, 1.4)
        col_r = ring * math.sin(math.pi / n) * rng.uniform(0.25, 0.5)
        side, cap = mat(), mat()
        phase = rng.uniform(0, 2 * math.pi)
        for k in range(n):
            a = phase + 2 * math.pi * k / n
            sb.cylinder([ring * math.cos(a), y + col_h / 2, ring * math.sin(a)], col_r, col_h / 2, side=side, cap=cap)
        y += col_h
        roof = radius * rng.uniform(0.05, 0.12)
        sb.box([0, y + roof / 2, 0], [ring + 2 * col_r, roof / 2, ring + 2 * col_r], _rot_y(phase), mats=mat())
        y += roof
        if rng.random() < 0.5:
            dome = ring * rng.uniform(0.4, 0.8)
            sb.sphere([0, y, 0], dome, mat())
            y += dome
        return y
    if style == "scatter":
        height = 0.0
        for _ in range(int(rng.integers(3, 8))):
            r = radius * rng.uniform(0.1, 0.3)
            a, d = rng.uniform(0, 2 * math.pi), rng.uniform(0, radius - r)
            x, z = d * math.cos(a), d * math.sin(a)
            kind = rng.choice(["box", "cylinder", "sphere"])
            if kind == "box":
                h = r * rng.uniform(0.5, 2.5)
                sb.box([x, h / 2, z], [r * 0.7, h / 2, r * 0.6], _rot_y(rng.uniform(0, 2 * math.pi)), mats=mat())
            elif kind == "cylinder":
                h = r * rng.uniform(0.5, 3.0)
                sb.cylinder([x, h / 2, z], r * 0.7, h / 2, side=mat(), cap=mat())
            else:
                h = 2 * r
                sb.sphere([x, r, z], r, mat())
            height = max(height, h)
        return height
    height = 0.0
    y = 0.0
    for _ in range(int(rng.integers(1, 5))):
        kind = rng.choice(["box", "cylinder", "sphere"])
        r = radius * rng.uniform(0.25, 0.6)
        offset = rng.normal(0, radius * 0.15, 2)
        offset = offset * min(1.0, (radius - r) / max(np.linalg.norm(offset), 1e-9))
        if kind == "box":
            h = r * rng.uniform(0.6, 1.8)
            sb.box([offset[0], y + h / 2, offset[1]], [r * 0.7, h / 2, r * rng.uniform(0.4, 0.7)],
                   _rot_y(rng.uniform(0, 2 * math.pi)), mats=[mat() for _ in range(6)])
        elif kind == "cylinder":
            h = r * rng.uniform(0.5, 2.5)
            sb.cylinder([offset[0], y + h / 2, offset[1]], r * rng.uniform(0.4, 0.8), h / 2,
                        _rot_y(rng.uniform(0, 2 * math.pi)), side=mat(), cap=mat())
        else:
            h = 2 * r * 0.8
            sb.sphere([offset[0], y + h / 2, offset[1]], h / 2, mat())
        y += h * rng.uniform(0.6, 1.0)
        height = max(height, y)
    return height


def _point_lights(rng: np.random.Generator, dims: np.ndarray) -> Lights:
    n = int(rng.integers(1, 4))
    pos = rng.uniform([0.2, dims[1] * 0.7, 0.2], [dims[0] - 0.2, dims[1] - 0.1, dims[2] - 0.2], (n, 3))
    temp = rng.uniform(-1, 1, (n, 1))  # warm to cool
    rgb = (1 + 0.15 * temp * np.array([[1.0, 0.0, -1.0]])) * rng.uniform(0.8, 2.0, (n, 1)) * (dims.mean() / 4)
    ndir = int(rng.integers(0, 2))
    dirs = rng.normal(size=(ndir, 3)) - np.array([0, 1.5, 0])
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True).clip(1e-9)
    return Lights(torch.tensor(pos, dtype=torch.float32), torch.tensor(rgb / n ** 0.5, dtype=torch.float32),
                  torch.tensor(dirs, dtype=torch.float32).reshape(-1, 3),
                  torch.tensor(rng.uniform(0.2, 0.6, (ndir, 3)), dtype=torch.float32).reshape(-1, 3),
                  torch.tensor(rng.uniform(0.15, 0.4) * np.ones(3), dtype=torch.float32))


def _key_fill_lights(rng: np.random.Generator, frame: np.ndarray | None = None) -> Lights:
    """Directional key + fill; with ``frame`` (a ``(3, 3)`` camera-to-world rotation) the directions
    are given in the camera frame and so move with it (turntable)."""
    dirs = np.array([[rng.uniform(-1, 1), rng.uniform(0.3, 1.0), rng.uniform(0.2, 1.0)],
                     [rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(0.2, 1.0)]])
    if frame is not None:
        dirs = dirs @ frame.T
    else:
        dirs[:, 1] = -np.abs(dirs[:, 1]) - 0.3  # from above, in the world
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    rgb = np.array([[rng.uniform(0.6, 1.1)], [rng.uniform(0.1, 0.4)]]) * np.exp(rng.normal(0, 0.08, (2, 3)))
    return Lights(torch.zeros(0, 3), torch.zeros(0, 3), torch.tensor(dirs, dtype=torch.float32),
                  torch.tensor(rgb, dtype=torch.float32),
                  torch.tensor(rng.uniform(0.1, 0.3) * np.ones(3), dtype=torch.float32))


# --------------------------------------------------------------------------- regimes
@dataclass
class _Rig:
    sb: _SceneBuilder
    w2c: np.ndarray               # (N, 4, 4)
    fov: float
    lights: list[Lights]          # one per view
    background: tuple[np.ndarray, np.ndarray]  # colours at the bottom / top of the view


def _walk(rng, sb, cfg, params) -> _Rig:
    dims = np.array([rng.uniform(3, 9), rng.uniform(2.4, 3.6), rng.uniform(3, 10)])
    margin = 0.5
    baseline = min(math.exp(rng.uniform(*np.log(cfg.walk_baseline_m))), 0.8 * (min(dims[0], dims[2]) - 2 * margin))
    diagonal = float(np.hypot(dims[0], dims[2]))
    for _ in range(50):
        start = np.array([rng.uniform(margin, dims[0] - margin), rng.uniform(1.0, 1.9),
                          rng.uniform(margin, dims[2] - margin)])
        # Mostly look into the room (as walkthrough videos do), sometimes anywhere, walls included.
        yaw = rng.uniform(0, 360)
        if rng.random() < 0.85:
            for _ in range(20):
                look = rng.uniform([0.0, 0.0], dims[[0, 2]])
                if np.hypot(*(look - start[[0, 2]])) > 0.4 * diagonal:
                    yaw = math.degrees(math.atan2(look[0] - start[0], look[1] - start[2]))
                    break
        move = math.radians(yaw + rng.choice([0.0, 90.0, -90.0, 180.0]) + rng.normal(0, 25))
        step = np.array([math.sin(move), rng.normal(0, 0.05), math.cos(move)]) * baseline
        end = start + step
        if np.all(end[[0, 2]] > margin) and np.all(end[[0, 2]] < dims[[0, 2]] - margin):
            break
    else:  # no straight walk fits: walk from the start towards the middle of the room
        towards = dims / 2 - start
        end = start + min(baseline, 0.5 * float(np.linalg.norm(towards))) * towards / np.linalg.norm(towards)
    yaw_change, pitch0, pitch_change = rng.normal(0, 8), rng.normal(0, 6), rng.normal(0, 3)
    roll0, roll_change = rng.normal(0, 1.5), rng.normal(0, 1)
    wobble = rng.normal(0, 0.02, 3)
    w2c = []
    for s in params:
        eye = start + s * (end - start) + wobble * math.sin(math.pi * s)
        w2c.append(roll_pitch_yaw(eye, yaw + s * yaw_change, pitch0 + s * pitch_change, roll0 + s * roll_change))
    _room(sb, dims, [(start, end)], clearance=0.35, num_objects=int(rng.integers(3, 11)))
    fov = sample_fov(rng, cfg.fov_range_deg)
    lights = _point_lights(rng, dims)
    return _Rig(sb, np.stack(w2c), fov, [lights] * len(params), (np.zeros(3), np.zeros(3)))


def _forward(rng, sb, cfg, params) -> _Rig:
    dims = np.array([rng.uniform(3, 8), rng.uniform(2.4, 3.6), rng.uniform(4, 10)])
    eye0 = np.array([rng.uniform(0.3, 0.7) * dims[0], rng.uniform(0.8, 1.8), rng.uniform(0.3, 0.8)])
    focus = np.array([rng.uniform(0.3, 0.7) * dims[0], rng.uniform(0.3, 1.5), dims[2] * rng.uniform(0.5, 0.9)])
    dist = float(np.linalg.norm(focus - eye0))
    baseline = math.exp(rng.uniform(*np.log(cfg.forward_baseline))) * dims[2]
    right = np.cross(focus - eye0, [0, 1, 0])
    right /= np.linalg.norm(right)
    up = np.cross(right, focus - eye0)
    up /= np.linalg.norm(up)
    # LLFF-like: a sweep across the image plane with a little vertical spread; all views look at
    # nearly the same point far ahead.
    phase = rng.uniform(0, 2 * math.pi)
    w2c = []
    for s in params:
        eye = eye0 + baseline * ((s - 0.5) * right + 0.3 * math.sin(2 * math.pi * s + phase) * up)
        target = focus + rng.normal(0, 0.01 * dist, 3)
        w2c.append(look_at(eye, target, rng.normal(0, 1.0)))
    w2c = np.stack(w2c)
    ends = (eye0 - baseline * right, eye0 + baseline * right)
    _room(sb, dims, [ends], clearance=0.4, num_objects=int(rng.integers(5, 12)), focus=focus[[0, 2]])
    fov = sample_fov(rng, (cfg.fov_range_deg[0], min(cfg.fov_range_deg[1], 80.0)) if
                     cfg.fov_range_deg[0] < 80 else cfg.fov_range_deg)
    return _Rig(sb, w2c, fov, [_point_lights(rng, dims)] * len(params), (np.zeros(3), np.zeros(3)))


def _ring(rng, sb, cfg, params, turntable: bool) -> _Rig:
    radius = 1.0
    backdrops = ["dark", "plain", "table"] if turntable else ["dark", "plain", "table", "room"]
    weights = np.array([0.4, 0.35, 0.25] if turntable else [0.3, 0.2, 0.2, 0.3])
    backdrop = backdrops[rng.choice(len(backdrops), p=weights / weights.sum())]
    height = _object(sb, radius)
    if rng.random() < 0.4:  # a pedestal lifts the object, as on a turntable or gantry
        ped_h = rng.uniform(0.1, 0.6)
        for box in sb.boxes:
            box[0][1] += ped_h
        for cyl in sb.cylinders:
            cyl[0][1] += ped_h
        for sph in sb.spheres:
            sph[0][1] += ped_h
        sb.cylinder([0, ped_h / 2, 0], radius * rng.uniform(0.6, 1.0), ped_h / 2)
        height += ped_h
    center = np.array([0.0, height / 2, 0.0])
    bound = math.sqrt((0.85 * radius) ** 2 + (height / 2) ** 2)  # most parts stay within 0.85 radius
    fov = sample_fov(rng, cfg.fov_range_deg)
    H, W = cfg.size
    fov_min_side = math.degrees(2 * math.atan(math.tan(math.radians(fov) / 2) * min(H, W) / W))
    distance = bound / math.sin(math.radians(fov_min_side) / 2) * rng.uniform(0.75, 1.4)
    # Wide lenses frame the object from close by; never from inside it.
    distance = max(distance, 1.3 * _extent(sb, center))
    # Below the horizon only where nothing is under the object (a table or floor would be seen from below).
    elevation = math.radians(rng.uniform(-5 if backdrop in ("dark", "plain") else 5, 50))
    span = math.radians(math.exp(rng.uniform(*np.log(cfg.orbit_span_deg))))
    azimuth0 = rng.uniform(0, 2 * math.pi)
    direction = rng.choice([-1.0, 1.0])
    dist_jitter = rng.normal(0, 0.02, len(params))
    w2c = []
    for s, dj in zip(params, dist_jitter, strict=True):
        az = azimuth0 + direction * s * span
        d = distance * (1 + dj)
        eye = center + d * np.array([math.cos(elevation) * math.sin(az), math.sin(elevation),
                                     math.cos(elevation) * math.cos(az)])
        w2c.append(look_at(eye, center + rng.normal(0, 0.03 * bound, 3), rng.normal(0, 1.0)))
    w2c = np.stack(w2c)
    if backdrop == "table":
        size = distance * rng.uniform(0.8, 1.5)
        sb.box([0, -0.025, 0], [size, 0.025, size], mats=sb.material(scale=(0.3, 2.0)))
    elif backdrop == "room":
        span_room = 2 * (distance + 1.0) * rng.uniform(1.05, 1.5)
        dims = np.array([span_room, max(distance * math.sin(elevation) + height + 1.5,
                                        rng.uniform(2.4, 4.0)), span_room])
        _room_shell(sb, dims)
    dark = backdrop in ("dark", "table") and rng.random() < 0.7
    if dark:
        bg = np.full(3, rng.uniform(0, 0.06)), np.full(3, rng.uniform(0, 0.06))
    else:
        c = rng.uniform(0.2, 0.9, 3)
        bg = c, np.clip(c * rng.uniform(0.8, 1.2, 3), 0, 1)
    if turntable:
        # The same draw for every view: the lights are fixed to the camera, so they turn with it.
        light_seed = int(rng.integers(1 << 31))
        lights = [_key_fill_lights(np.random.default_rng(light_seed), w[:3, :3].T) for w in w2c]
    else:
        lights = [_key_fill_lights(rng)] * len(params)
        if backdrop == "room":
            lights = [_merge(lights[0], _point_lights(rng, np.array([distance, 3.0, distance])))] * len(params)
    return _Rig(sb, w2c, fov, lights, bg)


def _extent(sb: _SceneBuilder, center: np.ndarray) -> float:
    """Radius about ``center`` of a sphere holding every primitive built so far."""
    reach = [np.linalg.norm(c - center) + np.linalg.norm(h) for c, _, h, _, _ in sb.boxes]
    reach += [np.linalg.norm(c - center) + math.hypot(r, h) for c, _, r, h, _ in sb.cylinders]
    reach += [np.linalg.norm(c - center) + r for c, _, r, _ in sb.spheres]
    return float(max(reach, default=1.0))


def _merge(a: Lights, b: Lights) -> Lights:
    return Lights(torch.cat([a.point_pos, b.point_pos]), torch.cat([a.point_rgb, b.point_rgb]),
                  torch.cat([a.dir_dir, b.dir_dir]), torch.cat([a.dir_rgb, b.dir_rgb]), a.ambient)


def _room_shell(sb: _SceneBuilder, dims: np.ndarray) -> None:
    """A room centred on the origin in x, z around an object (orbit in a room)."""
    walls = [sb.material(scale=(0.5, 3.0)) for _ in range(4)]
    floor, ceiling = sb.material(scale=(0.5, 3.0)), sb.material({"noise": 1.0}, specular=False)
    sb.box([0, dims[1] / 2 - 0.001, 0], dims / 2, mats=[walls[0], walls[1], floor, ceiling, walls[2], walls[3]],
           inside=True)


# --------------------------------------------------------------------------- rendering
def _render_view(rig: _Rig, prims: Primitives, mats: Materials, atlas: Tensor, lights: Lights, K: np.ndarray,
                 w2c: np.ndarray, height: int, width: int, ss: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one view: colour ``(H, W, 3)``, z-depth at pixel centres ``(H, W)`` (0 = no surface) and
    the hit mask ``(H, W)``."""
    Kt = torch.tensor(K, dtype=torch.float32)
    R = torch.tensor(w2c[:3, :3], dtype=torch.float32)
    eye = torch.tensor(-w2c[:3, :3].T @ w2c[:3, 3], dtype=torch.float32)
    offsets = (torch.arange(ss, dtype=torch.float32) + 0.5) / ss
    v = torch.arange(height, dtype=torch.float32)[:, None] + offsets[None, :]   # (H, ss)
    u = torch.arange(width, dtype=torch.float32)[:, None] + offsets[None, :]    # (W, ss)
    vv = v.reshape(-1)[:, None].expand(height * ss, width * ss)
    uu = u.reshape(-1)[None, :].expand(height * ss, width * ss)
    centre_v = (torch.arange(height, dtype=torch.float32) + 0.5)[:, None].expand(height, width)
    centre_u = (torch.arange(width, dtype=torch.float32) + 0.5)[None, :].expand(height, width)
    pix = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
    if ss % 2 == 0:  # no subsample sits on the pixel centre: cast the centres for the GT depth too
        pix = torch.cat([pix, torch.stack([centre_u.reshape(-1), centre_v.reshape(-1)], -1)])
    # Camera-frame directions with z = 1, so the hit parameter is z-depth.
    cam = torch.cat([(pix - Kt[:2, 2]) / torch.stack([Kt[0, 0], Kt[1, 1]]), torch.ones(len(pix), 1)], -1)
    cam[:, 0] -= cam[:, 1] * Kt[0, 1] / Kt[0, 0]
    dirs_all = cam @ R
    n_sub = height * ss * width * ss
    bottom, top = (torch.tensor(c, dtype=torch.float32) for c in rig.background)
    colours, t_all = [], []
    # Chunks keep the rays x primitives tensors in cache (4x faster at 640x480 than one pass).
    for start in range(0, len(dirs_all), _RAY_CHUNK):
        dirs = dirs_all[start:start + _RAY_CHUNK]
        origins = eye.expand_as(dirs)
        hits = cast(eye, dirs, prims)  # one shared origin: a pinhole camera
        t_all.append(hits.t)
        if start < n_sub:
            albedo = sample_albedo(atlas, _ATLAS_GRID, hits, mats)
            up = dirs[:, 1] / dirs.norm(dim=-1)
            background = bottom + (top - bottom) * (0.5 + 0.5 * up[:, None])
            colours.append(shade(origins, dirs, hits, albedo, mats, lights, background))
    colour = torch.cat(colours)[:n_sub]
    hits_t = torch.cat(t_all)
    image = colour.reshape(height, ss, width, ss, 3).mean(dim=(1, 3))
    if ss % 2 == 0:
        t_centre = hits_t[n_sub:].reshape(height, width)
    else:
        t_centre = hits_t.reshape(height, ss, width, ss)[:, ss // 2, :, ss // 2]
    mask = torch.isfinite(t_centre)
    depth = torch.where(mask, t_centre, torch.zeros_like(t_centre))
    return image.numpy(), depth.numpy(), mask.numpy()


def near_far_from_depth(depth: np.ndarray, margin: float = 1.25, low_q: float = 1.0,
                        high_q: float = 99.0) -> tuple[float, float] | None:
    """Per-view bounds from a GT depth map ``(H, W)`` (0 = invalid): robust percentiles widened by
    ``margin``, and never inside the depth range (GT depth has no outliers, so every valid depth
    is kept within). ``None`` when the view sees no surface."""
    valid = depth[depth > 0]
    if valid.size == 0:
        return None
    lo, hi = np.percentile(valid, [low_q, high_q])
    near = min(lo / margin, valid.min() * 0.98)
    far = max(hi * margin, valid.max() * 1.02, near * 1.5)
    return float(near), float(far)


def _choose_regime(rng: np.random.Generator, cfg: ProceduralConfig) -> str:
    names = [r for r in REGIMES if cfg.regime_weights.get(r, 0) > 0]
    probs = np.array([cfg.regime_weights[r] for r in names], float)
    return names[rng.choice(len(names), p=probs / probs.sum())]


def _make_rig(rng, cfg, regime, params) -> _Rig:
    bank = texture_bank(cfg.texture_seed)
    sb = _SceneBuilder(rng, bank, cfg.specular_probability)
    if regime == "walk":
        return _walk(rng, sb, cfg, params)
    if regime == "forward":
        return _forward(rng, sb, cfg, params)
    return _ring(rng, sb, cfg, params, turntable=regime == "turntable")


def _render_rig(rng, rig: _Rig, cfg: ProceduralConfig, Ks: np.ndarray, photometric: PhotometricConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    H, W = cfg.size
    prims, mats, atlas = rig.sb.build()
    renders, depths, masks = [], [], []
    for K, w2c, lights in zip(Ks, rig.w2c, rig.lights, strict=True):
        img, depth, mask = _render_view(rig, prims, mats, atlas, lights, K, w2c, H, W, cfg.supersample)
        renders.append(img)
        depths.append(depth)
        masks.append(mask)
    # One auto-exposure for the capture, from the first view's lit surfaces.
    lum = renders[0].mean(-1)
    ref = np.median(lum[masks[0]]) if masks[0].any() else np.median(lum)
    gain = rng.uniform(0.3, 0.55) / max(float(ref), 1e-3)
    vignette = capture_vignette(rng, photometric, H, W)
    images = [apply_photometric(np.clip(r * gain, 0, 4), rng, photometric, vignette) for r in renders]
    images = np.round(np.stack(images) * 255) / 255  # 8-bit values, as photos and the pool hold
    return images.astype(np.float32), np.stack(depths)


@contextlib.contextmanager
def _single_thread() -> Iterator[None]:
    """Run torch single-threaded: the ray caster issues many small ops, and two OpenMP threads
    make each of them slower as soon as another process competes for the cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def generate_sample(seed: int, cfg: ProceduralConfig | None = None) -> Sample:
    """Render one multi-view sample; a pure function of ``seed`` and ``cfg``.

    Returns a :class:`Sample` with ``num_context + num_target`` views in capture order.
    """
    with _single_thread():
        return _generate_sample(seed, cfg)


def _generate_sample(seed: int, cfg: ProceduralConfig | None) -> Sample:
    cfg = cfg or ProceduralConfig()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    H, W = cfg.size
    regime = _choose_regime(rng, cfg)
    params, context_idx, target_idx = view_parameters(rng, cfg.num_context, cfg.num_target,
                                                      cfg.target_extrapolation)
    rig = _make_rig(rng, cfg, regime, params)
    offset = rng.uniform(-cfg.principal_jitter, cfg.principal_jitter, 2)
    K = intrinsics_from_fov(rig.fov, H, W, (offset[0], offset[1]))
    Ks = np.repeat(K[None], len(params), 0)
    images, depth = _render_rig(rng, rig, cfg, Ks, cfg.photometric)
    scale = math.exp(rng.uniform(*np.log(cfg.world_scale)))
    depth = depth * scale
    w2c = rig.w2c.copy()
    w2c[:, :3, 3] *= scale
    bounds = [near_far_from_depth(d) for d in depth]
    known = [b for b in bounds if b is not None]
    fallback = (min(b[0] for b in known), max(b[1] for b in known)) if known else (0.1 * scale, 100.0 * scale)
    bounds = [b if b is not None else fallback for b in bounds]
    return Sample(
        images=torch.from_numpy(images).permute(0, 3, 1, 2).contiguous(),
        depth=torch.from_numpy(depth.astype(np.float32)),
        K=torch.from_numpy(Ks.astype(np.float32)),
        w2c=torch.from_numpy(w2c),
        near=torch.tensor([b[0] for b in bounds], dtype=torch.float32),
        far=torch.tensor([b[1] for b in bounds], dtype=torch.float32),
        context_idx=context_idx, target_idx=target_idx, regime=regime, seed=int(seed))


# --------------------------------------------------------------------------- files
def _photo_rig(rng: np.random.Generator, num_photos: int, size: tuple[int, int]) -> tuple[_Rig, np.ndarray]:
    """A furnished, richly textured room seen along a smooth arc around its middle (good for SfM:
    every photo overlaps its neighbours and nothing repeats)."""
    # Large, detailed, non-repeating textures: periodic patterns and tiling confuse matching.
    bank = texture_bank(0, size=512, per_kind=(12, 4, 0, 4, 0), oversample=4)
    rich = {"photo": 0.7, "text": 0.25, "noise": 0.05}
    sb = _SceneBuilder(rng, bank, specular_probability=0.1, kind_weights=rich, scale_boost=1.5,
                       kind_bias={"photo": 3.0, "text": 1.5, "noise": 0.1, "pattern": 0.0})
    dims = np.array([rng.uniform(6, 8), rng.uniform(2.8, 3.4), rng.uniform(6, 8)])
    focus = np.array([dims[0] / 2, 0.9, dims[2] / 2])
    radius = min(dims[0], dims[2]) / 2 - 1.0
    arc = math.radians(rng.uniform(100, 140))
    az0 = rng.uniform(0, 2 * math.pi)
    params = np.linspace(0, 1, num_photos)
    eyes = [focus + np.array([radius * math.sin(az0 + arc * s), 0.7 + 0.15 * math.sin(2 * math.pi * s),
                              radius * math.cos(az0 + arc * s)]) for s in params]
    w2c = np.stack([look_at(e, focus + np.array([0, 0.1 * math.sin(3 * s), 0]), 0.0) for e, s in
                    zip(eyes, params, strict=True)])
    segments = [(eyes[i], eyes[i + 1]) for i in range(len(eyes) - 1)]
    _room(sb, dims, segments, clearance=0.5, num_objects=10, focus=focus[[0, 2]])
    rig = _Rig(sb, w2c, 60.0, [_point_lights(rng, dims)] * num_photos, (np.zeros(3), np.zeros(3)))
    H, W = size
    K = intrinsics_from_fov(rig.fov, H, W)
    return rig, np.repeat(K[None], num_photos, 0)


def _usual_permissions(folder: Path) -> None:
    """Give an atomic_dir temporary (mkdtemp: owner-only) the permissions a plain mkdir would."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(folder, 0o777 & ~umask)


def photo_folder_cameras(seed: int, num_photos: int = 24, size: tuple[int, int] = (480, 640)
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The GT cameras of :func:`write_photo_folder`'s photos: ``K`` ``(N, 3, 3)``, ``w2c`` ``(N, 4, 4)``
    (for checking SfM poses; nothing is rendered)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD340]))
    rig, Ks = _photo_rig(rng, num_photos, size)
    return Ks, rig.w2c


def write_photo_folder(seed: int, out_dir: str | os.PathLike, num_photos: int = 24,
                       size: tuple[int, int] = (480, 640), overwrite: bool = True) -> list[Path]:
    """Write ``num_photos`` JPEGs of one textured room along a smooth capture arc (for SfM demos).

    Returns the photo paths. The folder holds the photos only, as a user's photo folder would.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD340]))
    rig, Ks = _photo_rig(rng, num_photos, size)
    cfg = ProceduralConfig(size=size, supersample=1)  # photo-sized renders: aliasing is mild, 4x cheaper
    mild = PhotometricConfig(exposure_sigma=0.05, white_balance_sigma=0.01, vignette_max=0.15,
                             blur_sigma_max=0.0, noise_max=0.005, jpeg_quality=None)
    with _single_thread():
        images, _ = _render_rig(rng, rig, cfg, Ks, mild)
    out_dir = Path(out_dir)
    paths = []
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        _usual_permissions(tmp)
        for i, img in enumerate(images):
            save_image(tmp / f"photo_{i:03d}.jpg", img, quality=92)
            paths.append(out_dir / f"photo_{i:03d}.jpg")
    return paths


def write_scene(seed: int, out_dir: str | os.PathLike, cfg: ProceduralConfig | None = None,
                num_views: int | None = None, overwrite: bool = True) -> Scene:
    """Write one generated sample as a pointweave Scene folder (PNG images, ``.npy`` z-depth,
    GT cameras, per-view near/far). ``num_views`` overrides the context/target count (all views
    are written in capture order; the provenance records which were context)."""
    cfg = cfg or ProceduralConfig()
    if num_views is not None:
        cfg = ProceduralConfig(**{**cfg.__dict__, "num_context": 2, "num_target": max(num_views - 2, 0)})
    sample = generate_sample(seed, cfg)
    out_dir = Path(out_dir)
    H, W = cfg.size
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        _usual_permissions(tmp)
        (tmp / "images").mkdir()
        (tmp / "depths").mkdir()
        views = []
        for i in range(sample.images.shape[0]):
            name = f"view_{i:03d}"
            save_image(tmp / "images" / f"{name}.png", sample.images[i].permute(1, 2, 0).numpy())
            np.save(tmp / "depths" / f"{name}.npy", sample.depth[i].numpy())
            views.append(View(name, f"images/{name}.png", W, H, sample.K[i].double().numpy(),
                              sample.w2c[i].numpy(), float(sample.near[i]), float(sample.far[i]),
                              f"depths/{name}.npy"))
        scene = Scene(tmp, views, {"importer": "procedural", "seed": int(seed), "regime": sample.regime,
                                   "context": sample.context_idx, "targets": sample.target_idx,
                                   "kinds": list(KINDS)})
        scene.save(tmp)
    return Scene.load(out_dir)
