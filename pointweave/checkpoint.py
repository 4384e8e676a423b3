"""Checkpoints: weights-only, atomic, and carrying their preset and config.

A checkpoint is ``torch.save`` of a plain dict (tensors, numbers, strings, lists, dicts)::

    {"format": "pointweave.checkpoint", "version": 1, "preset": "cpu",
     "model_config": {...dataclasses.asdict(ModelConfig)...},
     "model": state_dict, "train": {...optional trainer state...}}

It is always read with ``torch.load(weights_only=True)``: a file carrying any other
Python object (a pickle payload) is refused rather than executed.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import typing
import zipfile
from pathlib import Path
from typing import Any

import torch

from .atomic import atomic_file
from .errors import CheckpointError

__all__ = ["save_checkpoint", "load_checkpoint", "dataclass_from_dict", "FORMAT", "VERSION"]

FORMAT = "pointweave.checkpoint"
VERSION = 1


def save_checkpoint(path: str | os.PathLike, model_state: dict[str, torch.Tensor], preset: str,
                    model_config: dict[str, Any], train: dict[str, Any] | None = None,
                    provenance: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint atomically (temporary file, then rename); returns its path.

    ``train`` holds trainer state for ``--resume``; ``provenance`` plain facts about where the
    weights came from (e.g. the scene a model was adapted on).
    """
    payload: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "preset": preset,
        "model_config": model_config,
        "model": {k: v.detach().cpu() for k, v in model_state.items()},
    }
    if train is not None:
        payload["train"] = train
    if provenance is not None:
        payload["provenance"] = provenance
    path = Path(path)
    with atomic_file(path, overwrite=True) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | os.PathLike, expected_preset: str | None = None,
                    map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint written by :func:`save_checkpoint`.

    Raises:
        CheckpointError: one line naming the file when it is missing, truncated, carries a
        pickle payload, is not a PointWeave checkpoint, or was trained for another preset.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        first = (str(err).strip().splitlines() or ["unsupported object"])[0]
        raise CheckpointError(
            f"{path}: refused: it holds Python objects beyond tensors and plain data, which could run code "
            f"when loaded ({first[:120]}); only weights-only PointWeave checkpoints are accepted") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as err:
        detail = (str(err).strip().splitlines() or [type(err).__name__])[0][:120]
        raise CheckpointError(f"{path}: truncated or corrupt checkpoint ({detail}); copy it again or retrain") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a PointWeave checkpoint (no '{FORMAT}' header)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')!r} is not supported "
                              f"(this PointWeave reads version {VERSION})")
    for key in ("preset", "model_config", "model"):
        if key not in payload:
            raise CheckpointError(f"{path}: checkpoint is missing {key!r}")
    if expected_preset is not None and payload["preset"] != expected_preset:
        raise CheckpointError(f"{path}: checkpoint was trained for preset {payload['preset']!r}, not "
                              f"{expected_preset!r}; pass --preset {payload['preset']} or another checkpoint")
    return payload


def dataclass_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (possibly nested) dataclass from ``dataclasses.asdict`` output.

    Unknown keys raise ``TypeError`` so a config from another version is not silently misread.
    """
    hints = typing.get_type_hints(cls)
    kwargs = {}
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise TypeError(f"{cls.__name__} has no fields {sorted(unknown)}")
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        hint = hints.get(f.name)
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = dataclass_from_dict(hint, value)
        elif isinstance(value, list) and typing.get_origin(hint) is tuple:
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)
