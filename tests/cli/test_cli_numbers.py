"""Numeric options of the rendering commands are checked at parse time: one line naming the option."""

from __future__ import annotations

import pytest

from pipelines.cli import main

FLYTHROUGH_BAD = [("--fps", "0"), ("--fps", "-1"), ("--fps", "nan"), ("--crf", "99"), ("--crf", "-1"),
                  ("--memory-budget", "-5"), ("--chunk", "0"), ("--adapt-seconds", "-1"), ("--encode-size", "3x3"),
                  ("--encode-size", "250x250"), ("--K", "0"), ("--K", "abc"), ("--frames", "1"), ("--context", "9"),
                  ("--context", "1"), ("--contact-frames", "0"), ("--blend", "-1"), ("--size", "0x0"),
                  ("--size", "-1x5"), ("--size", "abc"), ("--k-min", "-3")]


def _bad(capsys, argv: list[str], option: str) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2
    assert len(err.splitlines()) == 1, err
    assert option in err and "--help" in err
    return err


@pytest.mark.parametrize("option, value", FLYTHROUGH_BAD)
def test_flythrough_rejects_bad_numbers(capsys, tmp_path, option, value):
    err = _bad(capsys, ["flythrough", str(tmp_path), "-o", str(tmp_path / "x.mp4"), f"{option}={value}"], option)
    assert value in err or "WxH" in err or "integer" in err or "number" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("option, value", [("--fps", "0"), ("--K", "0"), ("--crf", "52"), ("--frames", "0")])
def test_render_rejects_bad_numbers(capsys, tmp_path, option, value):
    _bad(capsys, ["render", "--points", str(tmp_path / "p.ply"), "-o", str(tmp_path / "x.mp4"), f"{option}={value}"],
         option)


@pytest.mark.parametrize("option, value", [("--context", "1"), ("--encode-size", "30x30"), ("--encode-size", "8x8")])
def test_export_ply_rejects_bad_numbers(capsys, tmp_path, option, value):
    _bad(capsys, ["export-ply", str(tmp_path), "-o", str(tmp_path / "p.ply"), f"{option}={value}"], option)


@pytest.mark.parametrize("option, value", [("--fps", "240"), ("--crf", "0"), ("--crf", "51"), ("--K", "512"),
                                           ("--encode-size", "64x32"), ("--blend", "0"), ("--context", "8")])
def test_edges_of_the_ranges_are_accepted(option, value):
    from pipelines.cli import build_parser

    args = build_parser().parse_args(["flythrough", "in", "-o", "x.mp4", f"{option}={value}"])
    assert getattr(args, option.lstrip("-").replace("-", "_")) is not None
