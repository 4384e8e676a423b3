"""The front half of a fly-through: the input resolved to a Scene (loaded, reused or ingested),
the model loaded (and optionally adapted to the Scene), the covering context set chosen and,
where needed, encoded; also the model and device of a saved point set (``pointweave render``)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.render.config import (
    ENCODE_LONG_SIDE,
    MAX_VIDEO_LONG_SIDE,
    SIZE_MULTIPLE,
    FlythroughConfig,
    FlythroughError,
    check_options,
    context_too_large,
)
from pipelines.render.frame_context import default_context_count
from pipelines.render.report import say
from pointweave.errors import PointWeaveError
from pointweave.normalize import Similarity
from pointweave.scene import SCENE_FILE, Scene

__all__ = ["Encoded", "default_video_size", "encode_input", "encode_size_for", "model_for_points", "prepare_input",
           "resolve_device", "resolve_scene", "save_points", "working_size"]


def working_size(aspect_hw: tuple[int, int], long_side: int = ENCODE_LONG_SIDE,
                 multiple: int = SIZE_MULTIPLE) -> tuple[int, int]:
    """``(H, W)`` with the aspect of ``aspect_hw``, long side ``long_side``, both multiples of ``multiple``."""
    h0, w0 = aspect_hw
    s = long_side / max(h0, w0)
    h = max(multiple, int(round(h0 * s / multiple)) * multiple)
    w = max(multiple, int(round(w0 * s / multiple)) * multiple)
    return h, w


def default_video_size(cfg: FlythroughConfig, first_hw: tuple[int, int], encode_size: tuple[int, int]
                       ) -> tuple[int, int]:
    """The video size when ``--size`` is not given: the first context photo's aspect at its own long side,
    at most :data:`~pipelines.render.config.MAX_VIDEO_LONG_SIDE`, even (H.264 4:2:0); the encode size with
    ``--detail off`` (the network then renders every output pixel)."""
    if cfg.detail == "off":
        return encode_size
    long_side = min(max(first_hw), MAX_VIDEO_LONG_SIDE)
    return working_size(first_hw, long_side=long_side, multiple=2)


def encode_size_for(cfg: FlythroughConfig, first_hw: tuple[int, int]) -> tuple[int, int]:
    """The context views' working size (see :class:`~pipelines.render.config.FlythroughConfig`)."""
    if cfg.encode_size is not None:
        size = cfg.encode_size
    elif cfg.size is not None:
        size = working_size(cfg.size, long_side=min(ENCODE_LONG_SIDE, max(cfg.size)))
    else:  # never upsample small inputs: it costs encode time and adds nothing
        size = working_size(first_hw, long_side=min(ENCODE_LONG_SIDE, max(first_hw)))
    if size[0] % SIZE_MULTIPLE or size[1] % SIZE_MULTIPLE:
        size = working_size(size, long_side=max(size))
    return size


def resolve_device(name: str) -> str:
    """``cpu``, ``cuda``, ``cuda:N`` or ``mps``, refused with a clear message when absent."""
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise FlythroughError(f"unknown device {name!r}; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FlythroughError(f"device {name!r} asked for but CUDA is not available here; use --device cpu")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise FlythroughError(f"device {name!r} asked for but MPS is not available here; use --device cpu")
    return str(dev)


def _scene_source_matches(scene_dir: Path, source: Path) -> bool:
    try:
        scene = Scene.load(scene_dir, check_images=False)
    except PointWeaveError:
        return False
    recorded = scene.provenance.get("source")
    if recorded is None:
        return False
    try:
        return Path(recorded).resolve() == source.resolve() or Path(recorded).resolve().parent == source.resolve()
    except OSError:
        return False


def resolve_scene(source: str | os.PathLike, scene_dir: Path, reingest: bool, progress: bool,
                  options: dict[str, Any] | None = None) -> tuple[Scene, float, str]:
    """A Scene for ``source``: loaded if it is one, else ingested into ``scene_dir`` (or reused).

    Returns the Scene, the ingest seconds and what was done (``scene``/``reused``/``ingested``).
    """
    source = Path(source)
    if not source.exists():
        raise FlythroughError(f"{source}: no such file or folder; pass a photo folder, a video or a Scene folder")
    if source.is_dir() and (source / SCENE_FILE).is_file():
        return Scene.load(source), 0.0, "scene"
    if (scene_dir / SCENE_FILE).is_file() and not reingest:
        if _scene_source_matches(scene_dir, source):
            return Scene.load(scene_dir), 0.0, "reused"
        raise FlythroughError(f"{scene_dir}: already holds a Scene of another input; pass --scene-dir elsewhere "
                              "or --reingest to replace it")
    if scene_dir.exists() and not reingest and (not scene_dir.is_dir() or any(scene_dir.iterdir())):
        raise FlythroughError(f"{scene_dir}: exists and is not a Scene; pass --scene-dir elsewhere or --reingest "
                              "to replace it")
    from ingest import ingest_any
    from ingest.photos import SfMConfig

    opts = dict(options or {})
    sfm = SfMConfig(progress=progress, **opts.pop("sfm", {}))
    t0 = time.perf_counter()
    scene, _report = ingest_any(source, scene_dir, sfm=sfm, overwrite=True, **opts)
    return scene, time.perf_counter() - t0, "ingested"


@dataclass
class Encoded:
    """What the front half of a fly-through produced: the Scene, the model and the path frame.

    ``context`` are the views that define the path frame (``similarity``: world → that frame),
    chosen to cover the Scene; ``points`` is their PointSet when it was encoded (fixed context, a PLY
    export), else None (per-frame context encodes sets as the frames need them).
    """

    scene: Scene
    points: Any  # pointweave.model.PointSet, batch 1, or None
    similarity: Similarity
    context: list[int]
    encode_size: tuple[int, int]
    model: Any
    info: Any  # pointweave.pretrained.ModelInfo
    near: float
    far: float
    how: str


def prepare_input(source: str | os.PathLike, cfg: FlythroughConfig, scene_dir: Path,
                  stages: dict[str, float], ingest_options: dict[str, Any] | None = None
                  ) -> tuple[Scene, Any, Any, str]:
    """Ingest if needed (with the importer's ``ingest_options``), load (and optionally adapt) the model:
    ``(scene, model, info, how)``."""
    from pointweave.pretrained import load_model

    device = resolve_device(cfg.device)
    check_options(cfg)
    scene, stages["ingest"], how = resolve_scene(source, scene_dir, cfg.reingest, cfg.progress, ingest_options or {})
    if len(scene) < 2:
        raise FlythroughError(f"{scene.path}: has {len(scene)} view; PointWeave needs at least 2")
    say(cfg.progress, f"scene {scene.root}: {len(scene)} views ({how}"
        + (f" in {stages['ingest']:.1f} s)" if how == "ingested" else ")"))
    t0 = time.perf_counter()
    model, info = load_model(cfg.preset, cfg.checkpoint, device=device, allow_untrained=cfg.untrained,
                             seed=cfg.seed, point_budget=cfg.point_budget, k_min=cfg.k_min,
                             decoder_precision=cfg.decoder_precision, refine=cfg.refine, agreement=cfg.agreement)
    stages["load_model"] = time.perf_counter() - t0
    if cfg.adapt_seconds > 0:
        # the accuracy end of the dial: fine-tune on this scene's own photos first
        from pipelines.training.adapt import AdaptConfig, adapt

        t0 = time.perf_counter()
        adapt(model, scene, AdaptConfig(seconds=cfg.adapt_seconds, seed=cfg.seed), device=device,
              progress=cfg.progress)
        stages["adapt"] = time.perf_counter() - t0
    return scene, model, info, how


def _path_frame(scene: Scene, context: list[int]) -> tuple[Similarity, float | None, float | None]:
    """The normalization of the ``context`` views (the path frame) and the Scene's near/far in it,
    without encoding anything."""
    from pointweave.normalize import normalize_poses

    w2c = torch.from_numpy(np.stack([scene.views[i].w2c for i in context]))
    _, _, sim = normalize_poses(w2c, None, [scene.views[i].name for i in context])
    nears = [v.near for v in scene.views if v.near is not None]
    fars = [v.far for v in scene.views if v.far is not None]
    near = min(nears) / sim.scale if nears else None
    far = max(fars) / sim.scale if fars else None
    return sim, near, far


def encode_input(source: str | os.PathLike, cfg: FlythroughConfig, scene_dir: Path,
                 stages: dict[str, float], encode: bool = True,
                 ingest_options: dict[str, Any] | None = None) -> Encoded:
    """Ingest if needed, load the model, choose the covering context set and its normalization
    (the path frame) and, with ``encode``, encode it (``export-ply``, ``--fixed-context``, ``--ply``)."""
    from ingest.select import select_context
    from pointweave.model.refine import support_count
    from pointweave.views import prepare_with_support

    scene, model, info, how = prepare_input(source, cfg, scene_dir, stages, ingest_options)
    t0 = time.perf_counter()
    V = cfg.context or default_context_count(scene)
    if V > len(scene):
        raise context_too_large(scene, V)
    context = select_context(scene, V)
    first = scene.views[context[0]]
    enc_size = encode_size_for(cfg, (first.height, first.width))
    if not encode:
        sim, near, far = _path_frame(scene, context)
        return Encoded(scene, None, sim, context, enc_size, model, info, near, far, how)
    with torch.inference_mode():
        ctx, _, support, sim = prepare_with_support(scene, context, support_count=support_count(info.options),
                                                    size=enc_size,
                                                    sparse_points=getattr(model, "reads_sparse_depth", True))
        device = resolve_device(cfg.device)
        points = model.encode(ctx.to(device), info.options, None if support is None else support.to(device))
    near, far = float(ctx.near.min()), float(ctx.far.max())
    stages["encode"] += time.perf_counter() - t0
    say(cfg.progress, f"encoded {V} context views ({', '.join(scene.views[i].name for i in context)}) at "
        f"{enc_size[1]}x{enc_size[0]} into {points.num_points} points in {stages['encode']:.1f} s "
        f"({'trained' if info.trained else 'UNTRAINED'} {info.preset} model)")
    return Encoded(scene, points, sim, context, enc_size, model, info, near, far, how)


def save_points(enc: Encoded, path: str | os.PathLike, frame: str = "world", seed: int = 0,
                overwrite: bool = False):
    """Export ``enc.points`` with :func:`pointweave.ply.save_ply`, recording how to render them again."""
    from pointweave.ply import save_ply

    scene = enc.scene
    return save_ply(enc.points, path, enc.similarity, preset=enc.info.preset, frame=frame,
                    source_images=[str(scene.image_path(i).resolve()) for i in enc.context],
                    context_indices=enc.context,
                    extra={"scene": str(Path(scene.root).resolve()), "model": enc.info.to_dict(), "seed": int(seed),
                           "encode_size": list(enc.encode_size)}, overwrite=overwrite)


def model_for_points(info, cfg: FlythroughConfig):
    """The model that produced a saved point set: ``--checkpoint``, else the checkpoint its
    sidecar names, else (with ``--untrained``) the same seeded random weights."""
    from pointweave.ply import PlyError
    from pointweave.pretrained import load_model

    recorded = info.extra.get("model", {}) if isinstance(info.extra.get("model"), dict) else {}
    checkpoint = cfg.checkpoint
    if checkpoint is None and recorded.get("checkpoint") and Path(recorded["checkpoint"]).is_file():
        checkpoint = recorded["checkpoint"]
    preset = cfg.preset or info.preset
    if preset != info.preset:
        raise PlyError(f"the points were encoded with preset {info.preset!r}, not {preset!r}; drop --preset or "
                       "export them again")
    untrained = checkpoint is None and (cfg.untrained or recorded.get("trained") is False)
    if checkpoint is None and not cfg.untrained:
        raise FlythroughError("the points were encoded with untrained weights; pass --untrained to render them "
                              "with the same seeded random weights, or --checkpoint PATH"
                              if recorded.get("trained") is False else
                              "no checkpoint given and the one the sidecar names is not here; pass --checkpoint")
    seed = int(info.extra.get("seed", cfg.seed))
    model, model_info = load_model(preset, checkpoint, device=resolve_device(cfg.device), allow_untrained=untrained,
                                   seed=seed, k_min=cfg.k_min, decoder_precision=cfg.decoder_precision)
    if (model.cfg.point_dim, model.cfg.rank) != (info.point_dim, info.rank):
        raise PlyError(f"the points have C={info.point_dim}, R={info.rank} but the model has C={model.cfg.point_dim}, "
                       f"R={model.cfg.rank}; use the checkpoint they were exported with")
    return model, model_info
