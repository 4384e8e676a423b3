"""What is in a procedural scene: the primitives, their materials and textures, and the lights.

:class:`SceneBuilder` collects boxes, cylinders and spheres with their materials (textures drawn
from a :class:`~synth.textures.TextureBank` into a per-sample atlas); :func:`furnished_room` and
:func:`place_object` fill it with a room or an object; :func:`point_lights` and
:func:`key_fill_lights` light it. Everything draws from the ``rng`` it is given, in a fixed order.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from .raycast import Lights, Materials, Primitives
from .textures import TextureBank

__all__ = ["ATLAS_GRID", "SceneBuilder", "furnished_room", "place_object", "room_shell", "extent", "point_lights",
           "key_fill_lights", "merge_lights", "rot_y", "random_rotation", "segment_distance"]

ATLAS_GRID = 4  # up to 16 distinct textures per sample


def rot_y(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class SceneBuilder:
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
        if len(self.slots) < ATLAS_GRID ** 2:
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
        self.spheres.append((np.asarray(center, float), random_rotation(self.rng), radius, mat))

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
        atlas = torch.zeros(3, ATLAS_GRID * S, ATLAS_GRID * S, dtype=torch.uint8)
        for slot, index in enumerate(self.slots):
            r, col = divmod(slot, ATLAS_GRID)
            atlas[:, r * S:(r + 1) * S, col * S:(col + 1) * S] = self.bank.textures[index]
        return prims, mats, atlas.unsqueeze(0).float() / 255


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance in the floor plane (x, z) from ``p`` to segment ``ab``."""
    p2, a2, b2 = p[[0, 2]], a[[0, 2]], b[[0, 2]]
    ab = b2 - a2
    t = np.clip(np.dot(p2 - a2, ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
    return float(np.linalg.norm(p2 - (a2 + t * ab)))


def furnished_room(sb: SceneBuilder, dims: np.ndarray, keep_clear: list[tuple[np.ndarray, np.ndarray]],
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
        return all(segment_distance(center, a, b) > radius + clearance for a, b in keep_clear)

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
            if all(segment_distance(center, a, b) > depth + clearance for a, b in keep_clear):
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
        rot = rot_y(yaw)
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
                sb.box(base + [0, y + h / 2, 0], [s * 0.7, h / 2, s * 0.6], rot_y(yaw + rng.uniform(-0.5, 0.5)))
                y += h
            sb.sphere(base + [0, y + radius * 0.25, 0], radius * 0.25)
        placed += 1


def place_object(sb: SceneBuilder, radius: float) -> float:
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
        sb.box([0, y + roof / 2, 0], [ring + 2 * col_r, roof / 2, ring + 2 * col_r], rot_y(phase), mats=mat())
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
                sb.box([x, h / 2, z], [r * 0.7, h / 2, r * 0.6], rot_y(rng.uniform(0, 2 * math.pi)), mats=mat())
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
                   rot_y(rng.uniform(0, 2 * math.pi)), mats=[mat() for _ in range(6)])
        elif kind == "cylinder":
            h = r * rng.uniform(0.5, 2.5)
            sb.cylinder([offset[0], y + h / 2, offset[1]], r * rng.uniform(0.4, 0.8), h / 2,
                        rot_y(rng.uniform(0, 2 * math.pi)), side=mat(), cap=mat())
        else:
            h = 2 * r * 0.8
            sb.sphere([offset[0], y + h / 2, offset[1]], h / 2, mat())
        y += h * rng.uniform(0.6, 1.0)
        height = max(height, y)
    return height


def point_lights(rng: np.random.Generator, dims: np.ndarray) -> Lights:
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


def key_fill_lights(rng: np.random.Generator, frame: np.ndarray | None = None) -> Lights:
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


def extent(sb: SceneBuilder, center: np.ndarray) -> float:
    """Radius about ``center`` of a sphere holding every primitive built so far."""
    reach = [np.linalg.norm(c - center) + np.linalg.norm(h) for c, _, h, _, _ in sb.boxes]
    reach += [np.linalg.norm(c - center) + math.hypot(r, h) for c, _, r, h, _ in sb.cylinders]
    reach += [np.linalg.norm(c - center) + r for c, _, r, _ in sb.spheres]
    return float(max(reach, default=1.0))


def merge_lights(a: Lights, b: Lights) -> Lights:
    return Lights(torch.cat([a.point_pos, b.point_pos]), torch.cat([a.point_rgb, b.point_rgb]),
                  torch.cat([a.dir_dir, b.dir_dir]), torch.cat([a.dir_rgb, b.dir_rgb]), a.ambient)


def room_shell(sb: SceneBuilder, dims: np.ndarray) -> None:
    """A room centred on the origin in x, z around an object (orbit in a room)."""
    walls = [sb.material(scale=(0.5, 3.0)) for _ in range(4)]
    floor, ceiling = sb.material(scale=(0.5, 3.0)), sb.material({"noise": 1.0}, specular=False)
    sb.box([0, dims[1] / 2 - 0.001, 0], dims / 2, mats=[walls[0], walls[1], floor, ceiling, walls[2], walls[3]],
           inside=True)
