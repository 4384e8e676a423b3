"""The one ``WxH`` parser: ``"640x480"`` → ``(H, W)`` = ``(480, 640)``.

Every size a user types (the CLI's ``--size``/``--encode-size``, the viewer's video-size box, the
scripts' ``--size``) goes through :func:`parse_size`, so they all accept the same spellings
(``640x480``, ``640X480``, ``640×480``; ``N`` for ``NxN`` where ``square`` allows it) and refuse bad
ones with the same one-line message. :func:`size_type` wraps it as an argparse ``type``.
"""

from __future__ import annotations

import argparse

from pointweave.errors import PointWeaveError

__all__ = ["SizeError", "parse_size", "size_type", "MAX_SIDE"]

MAX_SIDE = 8192


class SizeError(PointWeaveError, ValueError):
    """A ``WxH`` that is not two whole numbers in range."""


def parse_size(text: str, *, square: bool = False, minimum: int = 2, maximum: int = MAX_SIDE,
               multiple: int = 1) -> tuple[int, int]:
    """``"WxH"`` (or ``"N"`` with ``square``) → ``(H, W)``.

    Both sides must lie in ``[minimum, maximum]`` and be multiples of ``multiple``; anything else
    raises :class:`SizeError` naming the value and what would do.
    """
    parts = str(text).strip().lower().replace("×", "x").split("x")
    if square and len(parts) == 1:
        parts = parts * 2
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        spelled = "WIDTHxHEIGHT or N" if square else "WIDTHxHEIGHT"
        raise SizeError(f"size must be {spelled} in pixels (e.g. 256x256), got {text!r}") from None
    if min(width, height) < minimum or max(width, height) > maximum:
        raise SizeError(f"size {text!r} must be between {minimum}x{minimum} and {maximum}x{maximum}")
    if width % multiple or height % multiple:
        near = f"{max(minimum, width // multiple * multiple)}x{max(minimum, height // multiple * multiple)}"
        raise SizeError(f"size {text!r} must have both sides multiples of {multiple} (e.g. {near})")
    return height, width


def size_type(**limits):
    """An argparse ``type`` for :func:`parse_size` with these keyword ``limits``; the message of a
    bad value is :func:`parse_size`'s (argparse adds the option's name)."""
    def parse(text: str) -> tuple[int, int]:
        try:
            return parse_size(text, **limits)
        except SizeError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    parse.__name__ = "size"  # argparse's "invalid size value" wording
    return parse
