"""Write outputs under a temporary name and rename them into place at the end.

An interrupted or failed job therefore leaves either the complete output or nothing
under the final name, never a half-written file or folder.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .errors import OutputExistsError

__all__ = ["atomic_file", "atomic_dir", "check_output", "was_committed", "committed_count", "committed_since"]

# Outputs this process has renamed into place: a job interrupted after its output is complete (a SIGTERM
# while it prints its report) can then say so instead of claiming that nothing was written.
# A dict keeps them in the order they were completed (a multi-output job names what it kept).
_COMMITTED: dict[Path, None] = {}


def was_committed(path: str | os.PathLike) -> bool:
    """Whether this process has completed ``path`` with :func:`atomic_file` or :func:`atomic_dir`."""
    return Path(path).resolve() in _COMMITTED


def committed_count() -> int:
    """How many outputs this process has completed so far: a mark for :func:`committed_since`."""
    return len(_COMMITTED)


def committed_since(mark: int) -> list[Path]:
    """The outputs completed after ``mark`` (from :func:`committed_count`), in completion order."""
    return list(_COMMITTED)[mark:]


def _record(path: Path) -> None:
    resolved = path.resolve()
    _COMMITTED.pop(resolved, None)  # re-completing moves it to the end
    _COMMITTED[resolved] = None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _publish_mode(path: Path, directory: bool) -> None:
    """mkstemp/mkdtemp create owner-only entries; give the final output the usual umask mode."""
    base = 0o777 if directory else 0o666
    os.chmod(path, base & ~_umask())


def check_output(path: str | os.PathLike, overwrite: bool) -> Path:
    """Refuse an existing output unless ``overwrite``; returns the path as ``Path``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path}: output already exists; pass --overwrite to replace it")
    return path


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, overwrite: bool = True, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    ``suffix`` keeps the extension that writers (ffmpeg, open3d) use to pick a format.
    On any exception (KeyboardInterrupt included) the temporary file is removed.
    """
    path = check_output(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".partial{suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            _publish_mode(tmp_path, directory=False)
        os.replace(tmp_path, path)
        _record(path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path``.

    An existing ``path`` is only removed after the new folder is complete.
    """
    path = check_output(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = Path(tempfile.mkdtemp(prefix=f".{path.name}.partial.", dir=path.parent))
    try:
        yield tmp_path
        _publish_mode(tmp_path, directory=True)
        if path.exists():
            old = path.with_name(f".{path.name}.old.{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp_path, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp_path, path)
        _record(path)
    except BaseException:
        shutil.rmtree(tmp_path, ignore_errors=True)
        raise
