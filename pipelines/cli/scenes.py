"""Inputs that name a scene: a Scene folder, or a dataset folder imported once into a cache."""

from __future__ import annotations

from pathlib import Path


def scene_for(path: Path, cache: Path):
    """A :class:`pointweave.scene.Scene` from ``path``.

    A folder with ``scene.json`` is read as is; anything else `pointweave ingest` understands
    (Middlebury, LLFF, transforms.json, COLMAP, photo folders, ...) is imported into
    ``cache/<name>`` the first time and reused afterwards.
    """
    from ingest import ingest_any
    from pointweave.scene import Scene

    path = Path(path)
    if (path / "scene.json").is_file():
        return Scene.load(path)
    target = Path(cache) / path.name
    if (target / "scene.json").is_file():
        return Scene.load(target)
    scene, _ = ingest_any(path, target)
    return scene
