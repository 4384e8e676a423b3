"""Checked numbers of issue 18 that had no test of their own: `--K` above the points of a context set
is clamped with one warning, and the one `WxH` parser is the only one in the code."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipelines.render.context_render import clamp_k

REPO = Path(__file__).resolve().parents[2]


@given(st.integers(1, 512), st.integers(0, 10_000))
def test_k_is_clamped_to_the_points_there_are(k, points):
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        used = clamp_k(k, points)
    assert used == (k if k <= points else max(1, points))
    assert len(said) == (1 if k > points else 0)
    if k > points:
        assert f"--K {k}" in str(said[0].message) and f"{points} points" in str(said[0].message)


def test_k_clamp_warns_once_per_set():
    warned: set = set()
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        assert [clamp_k(100, 31, warned) for _ in range(3)] == [31, 31, 31]
    assert len(said) == 1
    assert clamp_k(None, 31) is None  # no --K: the preset's, untouched


# a width-by-height split anywhere but pipelines/sizes.py: split("x"), partition("x"), r"(\d+)x(\d+)"
_WXH = re.compile(r"""(split|partition)\(\s*["'][x×]["']|\\d\+\)?\s*\[?x""")


@pytest.mark.parametrize("package", ["pipelines", "pointweave", "ingest", "synth", "scripts", "benchmarks"])
def test_one_wxh_parser(package):
    offenders = [str(p.relative_to(REPO)) for p in sorted((REPO / package).rglob("*.py"))
                 if p != REPO / "pipelines" / "sizes.py" and _WXH.search(p.read_text(encoding="utf-8"))]
    assert offenders == [], f"parse WxH with pipelines.sizes.parse_size / size_type, not here: {offenders}"
    assert _WXH.search((REPO / "pipelines" / "sizes.py").read_text()) or package != "pipelines"
