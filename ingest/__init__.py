"""ingest: photos, videos and dataset files -> posed Scenes.

Conventions of other projects are converted here and only here: every Scene holds OpenCV
world-to-camera poses and pinhole pixel intrinsics, with per-view near/far where known.
This package imports ``pointweave`` but never ``pipelines``.
"""

from __future__ import annotations

import os

from .errors import IngestError
from .signals import restore_signal_handlers  # first: pycolmap's import, then Python's handlers back

__all__ = ["IngestError", "ingest_any", "restore_signal_handlers"]


def ingest_any(source: str | os.PathLike, out: str | os.PathLike, fmt: str | None = None, sfm=None,
               video=None, options=None, overwrite: bool = False):
    """Any supported input -> Scene folder ``out``. Returns ``(Scene, IngestReport)``.

    ``fmt`` (see :data:`ingest.detect.FORMATS`) is used as given. Without it the format comes from
    :func:`ingest.detect.detect`: its notes (formats passed over and why, a choice between several)
    are warnings, and when the chosen importer fails on a file it warns with that one line and falls
    back to the next candidate (photos last, by SfM), so a broken camera file never ends the ingest
    while the photos are still there.
    """
    import warnings

    from pointweave.atomic import check_output

    from .detect import FORMATS, detect

    if fmt is not None:
        if fmt not in FORMATS:
            raise IngestError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
        return _ingest_as(fmt, source, out, sfm, video, options, overwrite)
    check_output(out, overwrite)  # refuse before any work
    detection = detect(source, images=getattr(options, "images", None))
    for note in detection.notes():
        warnings.warn(note, stacklevel=2)
    candidates = detection.candidates
    passed_over = [f"{e.format}: {e.problem}" for e in detection.rejected]
    for k, candidate in enumerate(candidates):
        try:
            return _ingest_as(candidate.format, source, out, sfm, video, options, overwrite)
        except IngestError as err:
            line = str(err).splitlines()[0]
            if k + 1 == len(candidates):
                # the last candidate failed: say why the dataset files were passed over, on the same line
                raise IngestError(line + (f" (also tried {passed_over[0]})" if passed_over else "")) from None
            warnings.warn(f"{line}; falling back to {candidates[k + 1].format}", stacklevel=2)
            passed_over.insert(0, f"{candidate.format}: {line}")
    raise IngestError(f"{source}: nothing to ingest")  # detect() raises before an empty candidate list


def _ingest_as(fmt: str, source, out, sfm, video, options, overwrite: bool):
    if fmt == "photos":
        from .photos import ingest_photos

        return ingest_photos(source, out, sfm, overwrite=overwrite)
    if fmt == "video":
        from .video import ingest_video

        return ingest_video(source, out, video, sfm, overwrite=overwrite)
    from .formats import ImportOptions, get_importer

    if fmt == "colmap" and sfm is not None:  # a COLMAP database without a model is mapped with these
        from dataclasses import replace

        options = replace(options or ImportOptions(), sfm=sfm)
    return get_importer(fmt)(source, out, options, overwrite=overwrite)
