"""Camera rigs: where the views of a procedural sample stand, per capture regime.

A :class:`Rig` holds the scene being built, every view's ``w2c``, the field of view, the lights of
every view and the background. :func:`make_rig` builds the rig of a regime (``walk``, ``forward``,
``orbit``, ``turntable``); :func:`photo_rig` the smooth arc of :func:`synth.scenes.write_photo_folder`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .cameras import intrinsics_from_fov, look_at, roll_pitch_yaw, sample_fov
from .layout import (
    SceneBuilder,
    extent,
    furnished_room,
    key_fill_lights,
    merge_lights,
    place_object,
    point_lights,
    room_shell,
)
from .raycast import Lights
from .sample import REGIMES, ProceduralConfig, Regime
from .textures import texture_bank

__all__ = ["Backdrop", "Rig", "choose_regime", "make_rig", "photo_rig"]

#: What surrounds an orbited object: nothing dark, a plain colour, a table top, or a room.
Backdrop = Literal["dark", "plain", "table", "room"]


@dataclass
class Rig:
    """The views of one sample and what they see.

    Attributes:
        sb: the scene, built as the rig was placed (furniture keeps clear of the camera path).
        w2c: ``(N, 4, 4)`` OpenCV world-to-camera of every view.
        fov: horizontal field of view in degrees, shared by the views.
        lights: one :class:`~synth.raycast.Lights` per view (a turntable's turn with the camera).
        background: colours ``(3,)`` at the bottom and top of the view, where a ray hits nothing.
    """

    sb: SceneBuilder
    w2c: np.ndarray
    fov: float
    lights: list[Lights]
    background: tuple[np.ndarray, np.ndarray]


def walk_rig(rng: np.random.Generator, sb: SceneBuilder, cfg: ProceduralConfig, params: np.ndarray) -> Rig:
    """``walk``: a straight walk through a furnished room, one view per path parameter in ``params``."""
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
    furnished_room(sb, dims, [(start, end)], clearance=0.35, num_objects=int(rng.integers(3, 11)))
    fov = sample_fov(rng, cfg.fov_range_deg)
    lights = point_lights(rng, dims)
    return Rig(sb, np.stack(w2c), fov, [lights] * len(params), (np.zeros(3), np.zeros(3)))


def forward_rig(rng: np.random.Generator, sb: SceneBuilder, cfg: ProceduralConfig, params: np.ndarray) -> Rig:
    """``forward``: a small sideways sweep across a room, every view looking at one point far ahead."""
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
    furnished_room(sb, dims, [ends], clearance=0.4, num_objects=int(rng.integers(5, 12)), focus=focus[[0, 2]])
    fov = sample_fov(rng, (cfg.fov_range_deg[0], min(cfg.fov_range_deg[1], 80.0)) if
                     cfg.fov_range_deg[0] < 80 else cfg.fov_range_deg)
    return Rig(sb, w2c, fov, [point_lights(rng, dims)] * len(params), (np.zeros(3), np.zeros(3)))


def ring_rig(rng: np.random.Generator, sb: SceneBuilder, cfg: ProceduralConfig, params: np.ndarray,
             turntable: bool) -> Rig:
    """``orbit`` / ``turntable``: a ring around an object; with ``turntable`` the lights turn with the camera."""
    radius = 1.0
    backdrops = ["dark", "plain", "table"] if turntable else ["dark", "plain", "table", "room"]
    weights = np.array([0.4, 0.35, 0.25] if turntable else [0.3, 0.2, 0.2, 0.3])
    backdrop: Backdrop = backdrops[rng.choice(len(backdrops), p=weights / weights.sum())]
    height = place_object(sb, radius)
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
    distance = max(distance, 1.3 * extent(sb, center))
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
        room_shell(sb, dims)
    dark = backdrop in ("dark", "table") and rng.random() < 0.7
    if dark:
        bg = np.full(3, rng.uniform(0, 0.06)), np.full(3, rng.uniform(0, 0.06))
    else:
        c = rng.uniform(0.2, 0.9, 3)
        bg = c, np.clip(c * rng.uniform(0.8, 1.2, 3), 0, 1)
    if turntable:
        # The same draw for every view: the lights are fixed to the camera, so they turn with it.
        light_seed = int(rng.integers(1 << 31))
        lights = [key_fill_lights(np.random.default_rng(light_seed), w[:3, :3].T) for w in w2c]
    else:
        lights = [key_fill_lights(rng)] * len(params)
        if backdrop == "room":
            lights = [merge_lights(lights[0], point_lights(rng, np.array([distance, 3.0, distance])))] * len(params)
    return Rig(sb, w2c, fov, lights, bg)


def choose_regime(rng: np.random.Generator, cfg: ProceduralConfig) -> Regime:
    """A regime drawn by ``cfg.regime_weights``."""
    names = [r for r in REGIMES if cfg.regime_weights.get(r, 0) > 0]
    probs = np.array([cfg.regime_weights[r] for r in names], float)
    return names[rng.choice(len(names), p=probs / probs.sum())]


def make_rig(rng: np.random.Generator, cfg: ProceduralConfig, regime: Regime, params: np.ndarray) -> Rig:
    """The rig of ``regime``, its scene built with ``cfg``'s texture bank."""
    bank = texture_bank(cfg.texture_seed)
    sb = SceneBuilder(rng, bank, cfg.specular_probability)
    if regime == "walk":
        return walk_rig(rng, sb, cfg, params)
    if regime == "forward":
        return forward_rig(rng, sb, cfg, params)
    return ring_rig(rng, sb, cfg, params, turntable=regime == "turntable")


def photo_rig(rng: np.random.Generator, num_photos: int, size: tuple[int, int]) -> tuple[Rig, np.ndarray]:
    """A furnished, richly textured room seen along a smooth arc around its middle (good for SfM:
    every photo overlaps its neighbours and nothing repeats)."""
    # Large, detailed, non-repeating textures: periodic patterns and tiling confuse matching.
    bank = texture_bank(0, size=512, per_kind=(12, 4, 0, 4, 0), oversample=4)
    rich = {"photo": 0.7, "text": 0.25, "noise": 0.05}
    sb = SceneBuilder(rng, bank, specular_probability=0.1, kind_weights=rich, scale_boost=1.5,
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
    furnished_room(sb, dims, segments, clearance=0.5, num_objects=10, focus=focus[[0, 2]])
    rig = Rig(sb, w2c, 60.0, [point_lights(rng, dims)] * num_photos, (np.zeros(3), np.zeros(3)))
    H, W = size
    K = intrinsics_from_fov(rig.fov, H, W)
    return rig, np.repeat(K[None], num_photos, 0)
