"""What a consistency sweep runs: its axes, settings and methods (:mod:`pipelines.evaluation.sweeps`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from pointweave.options import RenderOptions

__all__ = ["Axis", "Method", "AXES", "CAMERA_AXES", "METHODS", "VALID_THRESHOLD", "AXIS_LABELS", "LOG_AXES",
           "Setting", "SweepGrid", "SweepConfig"]

#: A sweep axis: three target-camera changes, then the world scale with and without normalization.
Axis = Literal["roll", "fov", "anisotropy", "scale", "scale_unnormalized"]
#: A method scored on the changed cameras.
Method = Literal["model", "nearest", "splat"]
AXES: tuple[Axis, ...] = get_args(Axis)
CAMERA_AXES: tuple[Axis, ...] = ("roll", "fov", "anisotropy")
METHODS: tuple[Method, ...] = get_args(Method)
VALID_THRESHOLD = 0.999
AXIS_LABELS = {"roll": "roll (degrees)", "fov": "focal scale", "anisotropy": "fx/fy factor",
               "scale": "world scale (normalized)", "scale_unnormalized": "world scale (no normalization)"}
LOG_AXES = {"fov", "anisotropy", "scale", "scale_unnormalized"}


@dataclass(frozen=True)
class Setting:
    """One point of a sweep: ``axis`` in :data:`AXES` and its value (degrees, or a factor)."""

    axis: Axis
    value: float

    def __post_init__(self) -> None:
        if self.axis not in AXES:
            raise ValueError(f"unknown sweep axis {self.axis!r}; expected one of {AXES}")
        if self.axis != "roll" and not self.value > 0:
            raise ValueError(f"{self.axis} needs a positive factor, got {self.value!r}")

    @property
    def normalize(self) -> bool:
        """Whether the views are normalized (LagerNVS) before the methods see them."""
        return self.axis != "scale_unnormalized"

    @property
    def is_camera(self) -> bool:
        """True for roll/FOV/anisotropy (a target-camera change with a warped GT)."""
        return self.axis in CAMERA_AXES

    @property
    def key(self) -> str:
        return f"{self.value:g}"


@dataclass
class SweepGrid:
    """The settings of each axis; an empty tuple leaves that axis out.

    ``normalize`` lists the world-scale variants: True gives axis ``scale``, False
    ``scale_unnormalized`` (the same factors with normalization switched off).
    """

    roll_deg: tuple[float, ...] = (0.0, 15.0, 45.0, 90.0, 180.0)
    focal_scale: tuple[float, ...] = (0.5, 0.71, 1.0, 1.41, 2.0)
    anisotropy: tuple[float, ...] = (0.5, 0.71, 1.0, 1.41, 2.0)
    world_scale: tuple[float, ...] = (0.1, 0.32, 1.0, 3.2, 10.0)
    normalize: tuple[bool, ...] = (True, False)

    def settings(self) -> list[Setting]:
        """Every setting, axis by axis in :data:`AXES` order."""
        out = [Setting("roll", float(v)) for v in self.roll_deg]
        out += [Setting("fov", float(v)) for v in self.focal_scale]
        out += [Setting("anisotropy", float(v)) for v in self.anisotropy]
        for norm in (True, False):
            if norm in self.normalize:
                axis = "scale" if norm else "scale_unnormalized"
                out += [Setting(axis, float(v)) for v in self.world_scale]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) for k, v in dataclasses.asdict(self).items()}


@dataclass
class SweepConfig:
    """How each entry is evaluated. ``size`` is ``(H, W)``."""

    size: tuple[int, int] = (256, 256)
    """``(H, W)`` the views are prepared at."""
    methods: tuple[Method, ...] = METHODS
    """The methods scored."""
    options: RenderOptions = field(default_factory=RenderOptions)
    """How the model encodes and renders (K, budget, ...)."""
    examples: int = 1
    """Entries per set whose renders are saved as example PNGs."""
    grid: SweepGrid = field(default_factory=SweepGrid)
    """The settings of each axis."""

    def __post_init__(self) -> None:
        unknown = set(self.methods) - set(METHODS)
        if unknown:
            raise ValueError(f"unknown methods {sorted(unknown)}; expected a subset of {METHODS}")
