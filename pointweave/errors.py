"""The project's own error types.

Every error a user can cause (bad files, degenerate cameras, wrong checkpoints) is a
:class:`PointWeaveError`; the CLI prints its one-line message and exits non-zero, with
no traceback. Messages name the file or view and say how to fix it.
"""


class PointWeaveError(Exception):
    """Base class for user-facing errors (the CLI prints ``str(err)`` and exits 2)."""


class SceneError(PointWeaveError):
    """A Scene folder or ``scene.json`` is missing, malformed or inconsistent."""


class DegenerateCamerasError(PointWeaveError):
    """Cameras that cannot be normalized or used (coincident centres, non-rigid poses, ...)."""


class ImageError(PointWeaveError):
    """An image file that cannot be read or has an unusable size."""


class CheckpointError(PointWeaveError):
    """A checkpoint that is truncated, not weights-only, or of another preset."""


class OutputExistsError(PointWeaveError):
    """An output path exists and ``--overwrite`` was not given."""
