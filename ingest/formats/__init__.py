"""Importers: dataset folders with known cameras -> Scene (OpenCV w2c, pixel pinhole K).

Each module converts one convention, here and nowhere else, and writes the same Scene layout
through :func:`ingest.writer.write_scene`.
"""

from .common import ImportOptions

__all__ = ["ImportOptions", "IMPORTERS", "get_importer"]

IMPORTERS = ("colmap", "transforms_json", "llff", "middlebury", "dtu", "re10k")


def get_importer(name: str):
    """``name`` -> ``import_<name>(source, out, options, overwrite) -> (Scene, IngestReport)``."""
    import importlib

    module = {"colmap": "colmap_model"}.get(name, name)
    return getattr(importlib.import_module(f"ingest.formats.{module}"), f"import_{name}")
