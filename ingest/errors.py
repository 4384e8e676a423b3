"""Errors raised while turning photos, videos or dataset files into a Scene."""

from pointweave.errors import PointWeaveError

__all__ = ["IngestError"]


class IngestError(PointWeaveError):
    """Input that cannot become a Scene; the message names the file and what to try."""
