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


def too_few_views(folder, have: int, need: int, job: str, fix: str, what: str = "views"):
    """The one-line error of a scene too small for a job: the folder, its views (or ``what``), what
    ``job`` (e.g. ``"train --context 4 (4 context views and a target)"``) needs, and ``fix``."""
    from pointweave.errors import PointWeaveError

    return PointWeaveError(f"{folder}: {have} {what}, but {job} needs at least {need}; {fix}")


INGEST_MORE = "or ingest more photos of it (pointweave ingest)"


def check_triplet_views(folder, scene, gap: int, command: str) -> None:
    """Raise :func:`too_few_views` when ``scene`` has no neighbour triplet at ``--gap`` (context views ``gap``
    apart and the targets between need ``gap + 1`` views): ``eval`` and ``bench``."""
    if len(scene) < gap + 1:
        raise too_few_views(folder, len(scene), gap + 1, f"{command} --gap {gap} (context views {gap} apart and "
                            "the targets between)", f"lower --gap (2 needs 3 views) {INGEST_MORE}")


def views_before_ingest(path: Path) -> tuple[int, str] | None:
    """Views ``path`` can give at most, known without an ingest, and what they are: a Scene
    folder's views, a photo folder's photos (SfM registers at most those); None for videos and
    datasets."""
    from pointweave.scene import SCENE_FILE, Scene

    path = Path(path)
    if (path / SCENE_FILE).is_file():
        return len(Scene.load(path, check_images=False)), "views"
    if not path.is_dir():
        return None
    from ingest.detect import detect, find_photos
    from ingest.errors import IngestError

    try:
        if detect(path).format != "photos":
            return None
    except IngestError:
        return None  # the ingest itself says what is wrong with the folder
    return len(find_photos(path).files), "photos"


def require_context_views(path: Path, context: int | None, command: str) -> None:
    """``command --context N`` on an input with fewer than N views fails here, before anything runs."""
    if not context:
        return
    found = views_before_ingest(path)
    if found is not None and found[0] < context:
        raise too_few_views(path, found[0], context, f"{command} --context {context}",
                            f"lower --context (2 is the least) {INGEST_MORE}", what=found[1])


def scenes_with_views(paths, need: int, job: str, fix: str, command: str, min_views: int | None = None) -> list[Path]:
    """The Scene folders of ``paths`` (Scene folders, or folders of Scene folders) with at least
    ``need`` views. A Scene folder named itself with fewer fails in one line; one found inside a
    folder with fewer than ``min_views`` (default ``need``) is skipped with one warning line;
    none left fails in one line."""
    import sys

    from pipelines.training.data_mix import find_scenes
    from pointweave.errors import PointWeaveError
    from pointweave.scene import Scene

    named = {Path(p) for p in paths}
    floor = need if min_views is None else max(need, min_views)
    kept = []
    for folder in find_scenes(paths, min_views=0):
        have = len(Scene.load(folder, check_images=False))
        if folder in named and have < need:
            raise too_few_views(folder, have, need, job, fix)
        if folder not in named and have < floor:
            print(f"pointweave {command}: warning: {folder}: {have} views, fewer than the {floor} {job} needs; "
                  "skipped", file=sys.stderr)
            continue
        kept.append(folder)
    if not kept:
        raise PointWeaveError(f"{', '.join(str(p) for p in paths)}: no Scene with the {floor} views {job} needs; "
                              f"{fix}")
    return kept
