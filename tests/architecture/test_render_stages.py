"""The shape of ``pointweave/`` (issue 15): no import circle inside it, no function over 100 lines.

Both walk the source with :mod:`ast`, so every import counts, a function-level (lazy) one too:
a lazy import hides a circle from Python, not from a reader.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "pointweave"
MAX_FUNCTION_LINES = 100


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path, modules: set[str]) -> set[str]:
    """The ``pointweave`` modules that module ``name`` imports (anywhere in its body)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # "from . import x" imports the submodule x when there is one
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in modules:  # "pointweave.model.points.PointSet" -> its module
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def _import_graph() -> dict[str, set[str]]:
    sources = _sources()
    modules = set(sources)
    graph = {name: _imports(name, path, modules) for name, path in sources.items()}
    # importing a.b.c runs a/__init__ and a/b/__init__ first: a package's own __init__ is not an edge
    # of its submodules, but what the __init__ imports is reached through it
    for name in graph:
        graph[name] = {t for t in graph[name] if not name.startswith(t + ".")}
    return graph


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_import_walker_sees_relative_lazy_and_package_imports():
    graph = _import_graph()
    assert "pointweave.model.attention" in graph["pointweave.model.pointweave"]  # from .attention import ...
    assert "pointweave.cameras" in graph["pointweave.model.points"]  # from ..cameras import Cameras
    assert "pointweave.model" in graph["pointweave.pretrained"]  # a lazy import inside load_model
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_circle_inside_pointweave():
    cycle = _find_cycle(_import_graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle or [])


def test_pointweave_imports_neither_ingest_nor_pipelines():
    for name, path in _sources().items():
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            for target in names:
                assert target.split(".")[0] not in ("ingest", "pipelines", "synth"), f"{name} imports {target}"


def _long_functions(limit: int) -> list[str]:
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                length = node.end_lineno - first + 1
                if length > limit:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({length} lines)")
    return long


def test_no_function_in_pointweave_is_over_100_lines():
    assert _long_functions(MAX_FUNCTION_LINES) == []


def test_the_length_check_counts_decorators_and_bodies(tmp_path, monkeypatch):
    pkg = tmp_path / "pointweave"
    pkg.mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(100))
    (pkg / "m.py").write_text(f"@staticmethod\ndef long():\n{body}\n\ndef short():\n    return 1\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    monkeypatch.setattr(__import__(__name__), "PACKAGE", pkg)
    assert _long_functions(MAX_FUNCTION_LINES) == ["pointweave/m.py:2 long (102 lines)"]
