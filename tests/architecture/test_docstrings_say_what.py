"""Library code says what it does: no measurements, no issue numbers, no files outside the repository.

Measurements live in docs/results.md, history in CHANGELOG.md; a docstring that cites a figure or an
issue goes stale the day the figure or the tracker moves, and a path outside the checkout does not
exist on a user's machine.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("pointweave", "ingest", "pipelines", "synth")
FORBIDDEN = {
    "a measurement in dB": re.compile(r"\d\s?dB\b"),
    "an issue reference": re.compile(r"\bissues?\s?#?\d+", re.IGNORECASE),
    "a path outside the repository": re.compile(r"\.\./shared|/work/cache|/work/"),
    "a research note outside the repository": re.compile(r"\b(anchors|calibration|interop)\.md\b"),
}
SOURCES = sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def offending_lines(text: str) -> list[str]:
    """``"line N: what: the line"`` for every line of ``text`` that matches a FORBIDDEN pattern."""
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        for what, pattern in FORBIDDEN.items():
            if pattern.search(line):
                found.append(f"line {number}: {what}: {line.strip()}")
    return found


def test_the_patterns_catch_what_they_should():
    assert offending_lines("fox 26.46 -> 26.52 dB") and offending_lines("raw entropy lost 1.2 dB")
    assert offending_lines("(issue #17)") and offending_lines("until issue 15 the config")
    assert offending_lines("see ../shared/research/anchors.md §3")
    assert offending_lines("calibration.md: 0.18° vs 0.78°")
    assert not offending_lines('"""PSNR in dB per image."""')
    assert not offending_lines("return 10 * torch.log10(1 / mse)  # PSNR")


def test_sources_were_found():
    assert len(SOURCES) > 50, SOURCES


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_library_text_holds_no_measurement_issue_or_outside_path(path: Path):
    found = offending_lines(path.read_text(encoding="utf-8"))
    assert not found, f"{path.relative_to(ROOT)}:\n" + "\n".join(found)
