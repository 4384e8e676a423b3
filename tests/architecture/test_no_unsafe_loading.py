"""Safe loading, checked on the source: no pickle, eval or exec on user files anywhere."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("pointweave", "ingest", "pipelines", "scripts", "benchmarks")


def _sources():
    for pkg in PACKAGES:
        yield from sorted((REPO / pkg).rglob("*.py"))


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
                yield node, f"{func.value.id}.{func.attr}"
            elif isinstance(func, ast.Name):
                yield node, func.id


def test_every_torch_load_is_weights_only():
    offenders = []
    for path in _sources():
        for node, name in _calls(ast.parse(path.read_text(), str(path))):
            if name == "torch.load":
                flags = {kw.arg: kw.value for kw in node.keywords}
                value = flags.get("weights_only")
                if not (isinstance(value, ast.Constant) and value.value is True):
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, f"torch.load without weights_only=True: {offenders}"


def test_no_pickle_eval_or_exec():
    banned = {"eval", "exec", "pickle.load", "pickle.loads", "marshal.loads", "np.load_pickle"}
    offenders = []
    for path in _sources():
        tree = ast.parse(path.read_text(), str(path))
        for node, name in _calls(tree):
            if name in banned:
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno} {name}")
            if name in ("np.load", "numpy.load"):
                flags = {kw.arg: kw.value for kw in node.keywords}
                value = flags.get("allow_pickle")
                if value is not None and not (isinstance(value, ast.Constant) and value.value is False):
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno} np.load(allow_pickle=...)")
    assert not offenders, f"unsafe deserialization on user data: {offenders}"


def test_pointweave_imports_neither_ingest_nor_pipelines_and_ingest_not_pipelines():
    rules = {"pointweave": ("ingest", "pipelines"), "ingest": ("pipelines",)}
    offenders = []
    for pkg, forbidden in rules.items():
        for path in sorted((REPO / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = []
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                for name in names:
                    if name.split(".")[0] in forbidden:
                        offenders.append(f"{path.relative_to(REPO)}:{node.lineno} imports {name}")
    assert not offenders, f"data must flow ingest -> pointweave -> pipelines: {offenders}"
