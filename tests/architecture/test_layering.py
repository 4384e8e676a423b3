"""The shape of the house (issue 15): the layering rule and no import circle across all packages, no
function over 100 lines in ``ingest/``, ``pipelines/`` and ``synth/`` (``pointweave/``:
test_architecture_core.py), and scripts on the packages' public API.

Everything walks the source with :mod:`ast`, so every import counts, a function-level (lazy) one
too: a lazy import hides a circle from Python, not from a reader.
"""

from __future__ import annotations

import ast

import pytest
from import_graph import PACKAGES, ROOT, cycles, import_graph, imported_names, sources

# What each package may import of the others: data flows ingest -> Scene -> pointweave -> pipelines,
# and the generator (synth) makes Scenes from pointweave alone.
MAY_IMPORT = {
    "pointweave": set(),
    "ingest": {"pointweave"},
    "synth": {"pointweave"},
    "pipelines": {"pointweave", "ingest", "synth"},
}
MAX_FUNCTION_LINES = 100


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_between_modules():
    graph = import_graph()
    assert len(graph) > 100, "the walk found too few modules; is ROOT right?"
    assert cycles(graph) == []


def test_layering():
    files = sources()
    modules = set(files)
    bad = []
    for name, path in files.items():
        package = name.split(".")[0]
        for target, line in imported_names(name, path, modules):
            other = target.split(".")[0]
            if other in PACKAGES and other != package and other not in MAY_IMPORT[package]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    assert bad == []


@pytest.mark.parametrize("package", ["ingest", "pipelines", "synth"])
def test_no_function_over_100_lines(package):
    long = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({length} lines)")
    assert long == []


SCRIPTS = sorted((ROOT / "scripts").glob("*.py")) + sorted((ROOT / "benchmarks").glob("*.py"))


def _is_sys_path(node: ast.AST) -> bool:
    return (isinstance(node, ast.Attribute) and node.attr == "path" and isinstance(node.value, ast.Name)
            and node.value.id == "sys")


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_scripts_use_the_installed_packages_public_names(script):
    """No ``sys.path`` edit (the packages are installed: ``pip install -e .``) and no private name
    (``_x``, or a module ``_m``) imported from the packages."""
    problems = []
    for node in ast.walk(ast.parse(script.read_text(), str(script))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and _is_sys_path(node.func.value):
            problems.append(f"line {node.lineno}: sys.path.{node.func.attr}(...)")
        if isinstance(node, ast.Assign | ast.AugAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(_is_sys_path(t) for t in targets):
                problems.append(f"line {node.lineno}: assigns sys.path")
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
            private = [a.name for a in node.names if a.name.startswith("_")]
            private += [part for part in node.module.split(".") if part.startswith("_")]
            if private:
                problems.append(f"line {node.lineno}: from {node.module} import private {', '.join(private)}")
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] in PACKAGES and any(p.startswith("_") for p in parts):
                    problems.append(f"line {node.lineno}: import {alias.name} (private module)")
    assert problems == []
