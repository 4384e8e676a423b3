"""RealEstate10K-format ``.torch`` chunks (pixelSplat / MVSplat / DepthSplat layout).

A stage folder holds ``000000.torch, ...`` and ``index.json`` = ``{scene_key: chunk file}``. Each
chunk is a list of examples ``{"url", "timestamps" (N,), "cameras" (N, 18), "images": N encoded
JPEG byte tensors, "key"}``; a camera row is ``[fx, fy, cx, cy, 0, 0, w2c (3x4 row-major)]`` with
intrinsics normalized by the image width/height. The w2c is already OpenCV, so only K is
un-normalized; the JPEG bytes are written verbatim, so a re-import is exact.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from pointweave.atomic import atomic_dir, check_output
from pointweave.scene import Scene, SceneError, validate_pose

from ..errors import IngestError
from ..report import IngestReport
from ..writer import PosedImage, write_scene
from .common import Evidence, ImportOptions

__all__ = ["import_re10k", "read_index", "load_example", "example_to_posed", "probe", "looks_like_torch_file"]


def read_index(folder: Path) -> dict[str, Path]:
    """``index.json`` -> ``{key: chunk path}``; without one, the keys found in the chunks."""
    index_file = folder / "index.json"
    if index_file.is_file():
        try:
            index = json.loads(index_file.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise IngestError(f"{index_file}: not valid JSON ({err})") from None
        if not isinstance(index, dict) or not all(isinstance(v, str) and v for v in index.values()):
            raise IngestError(f"{index_file}: must map scene keys to chunk file names")
        return {str(k): folder / v for k, v in index.items()}
    chunks = [c for c in sorted(folder.glob("*.torch")) if looks_like_torch_file(c)]
    if not chunks:
        raise IngestError(f"{folder}: no index.json and no readable .torch chunks (RealEstate10K format)")
    return {str(ex.get("key")): chunk for chunk in chunks for ex in _load_chunk(chunk) if isinstance(ex, dict)}


def looks_like_torch_file(path: Path) -> bool:
    """A ``torch.save`` file: a zip archive with a ``data.pkl`` (or a legacy pickle), by its bytes."""
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as archive:
                return any(name.endswith("data.pkl") for name in archive.namelist())
        with open(path, "rb") as f:
            return f.read(2) == b"\x80\x02"
    except (OSError, zipfile.BadZipFile):
        return False


def probe(folder: Path, images: str | None = None) -> Evidence | None:
    """The evidence for RealEstate10K in ``folder``: ``.torch`` chunks that are torch files (and,
    with an ``index.json``, the scenes it lists whose chunk is one). The chunks are not unpickled.
    ``images`` (``--images``) is not used: the dataset's own files name their images.
    """
    chunks = sorted(folder.glob("*.torch"))
    if not chunks:
        return None
    readable = {c for c in chunks if c.is_file() and looks_like_torch_file(c)}
    if (folder / "index.json").is_file():
        index = read_index(folder)
        scenes = sum(chunk in readable for chunk in index.values())
        if not scenes:
            first = next(iter(index.values()), folder / "index.json")
            raise IngestError(f"{first}: {'missing or ' if not first.is_file() else ''}not a torch file (none of "
                              f"the {len(index)} scenes in index.json has a readable chunk)")
    else:
        scenes = len(readable)
        if not scenes:
            raise IngestError(f"{chunks[0]}: not a torch file (RealEstate10K chunks are torch.save archives)")
    return Evidence("re10k", scenes, tuple(str(c) for c in sorted(readable)[:3]))


def _load_chunk(path: Path) -> list[dict]:
    if not path.is_file():
        raise IngestError(f"{path}: chunk listed in index.json is missing")
    try:
        # weights_only: the chunks come from the internet; never unpickle arbitrary objects.
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types on truncated/foreign files
        raise IngestError(f"{path}: cannot read the chunk ({type(err).__name__}: {err})") from None
    if not isinstance(data, list):
        raise IngestError(f"{path}: a chunk must hold a list of examples")
    return data


def load_example(chunk: Path, key: str) -> dict:
    for example in _load_chunk(chunk):
        if isinstance(example, dict) and example.get("key") == key:
            return example
    raise IngestError(f"{chunk}: scene {key!r} not in this chunk (index.json is stale)")


def _suffix(data: bytes) -> str:
    if data[:2] == b"\xff\xd8":
        return ".jpg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    return ".jpg"


def example_to_posed(example: dict, where: str) -> list[PosedImage]:
    """One RE10K example -> its posed frames (pixel K, OpenCV w2c, original bytes)."""
    cameras = example.get("cameras")
    images = example.get("images")
    if not isinstance(cameras, torch.Tensor) or cameras.ndim != 2 or cameras.shape[1] != 18:
        raise IngestError(f"{where}: 'cameras' must be an (N, 18) tensor")
    if images is None or len(images) != cameras.shape[0]:
        raise IngestError(f"{where}: {0 if images is None else len(images)} images for {cameras.shape[0]} cameras")
    cams = cameras.to(torch.float64).numpy()
    timestamps = example.get("timestamps")
    posed = []
    for i, (row, encoded) in enumerate(zip(cams, images, strict=True)):
        data = encoded.numpy().tobytes() if isinstance(encoded, torch.Tensor) else bytes(encoded)
        try:
            with Image.open(io.BytesIO(data)) as img:
                w, h = img.size
        except Exception:  # PIL raises several types on corrupt bytes
            raise IngestError(f"{where}: frame {i}: image bytes are not a readable image") from None
        fx, fy, cx, cy = row[:4]
        K = np.array([[fx * w, 0.0, cx * w], [0.0, fy * h, cy * h], [0.0, 0.0, 1.0]])
        w2c = np.eye(4)
        w2c[:3] = row[6:].reshape(3, 4)  # kept bit-exact (float32 -> float64), not re-orthonormalized
        try:
            validate_pose(w2c, f"{where}: frame {i}")
        except SceneError as err:
            raise IngestError(str(err)) from None
        name = f"{int(timestamps[i])}" if timestamps is not None else f"{i:05d}"
        posed.append(PosedImage(name, K, w2c, w, h, encoded=data, suffix=_suffix(data)))
    return posed


def import_re10k(source: str | os.PathLike, out: str | os.PathLike, options: ImportOptions | None = None,
                 overwrite: bool = False) -> tuple:
    """One scene (``options.scene`` or the only one) -> ``out``; with several and no key given,
    every scene goes to ``out/<key>/`` (one atomic folder)."""
    options = options or ImportOptions()
    out = check_output(out, overwrite)
    folder = Path(source)
    index = read_index(folder)
    if not index:
        raise IngestError(f"{folder}/index.json: lists no scenes")
    if options.scene is not None:
        if options.scene not in index:
            raise IngestError(f"{folder}: scene {options.scene!r} not in index.json "
                              f"(first keys: {', '.join(list(index)[:5])})")
        keys = [options.scene]
    else:
        keys = list(index)
    report = IngestReport(source=str(folder), format="re10k")
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for key in keys:
            with report.stage("read"):
                example = load_example(index[key], key)
                posed = example_to_posed(example, f"{index[key]}: scene {key}")
            report.images_found += len(posed)
            report.images_registered += len(posed)
            provenance = {"importer": "re10k", "source": str(index[key]), "key": key,
                          "url": example.get("url"),
                          "options": {"working_size": options.working_size}}
            target = tmp if len(keys) == 1 else tmp / key
            with report.stage("write"):
                write_scene(target, posed, provenance, max_size=options.working_size, progress=options.progress)
        report.details["scenes"] = keys
        report.save(tmp)
    return (Scene.load(out) if len(keys) == 1 else Scene.load(out / keys[0])), report
