"""Every numeric option of every subcommand is checked at parse time: the test walks the argparse
parsers, so an option added later without a range fails here. Bad values (0 or below the range,
negative, NaN, inf, a word, huge) give one line naming the option and exit code 2; the range's
edges parse."""

from __future__ import annotations

import argparse
import math

import pytest

from pipelines.cli import build_parser, main

# positional arguments and required options, so that only the option under test can fail
REQUIRED = {"ingest": ["src", "-o", "out"], "info": ["x"], "flythrough": ["in", "-o", "x.mp4"],
            "render": ["--points", "p.ply", "-o", "x.mp4"], "export-ply": ["in", "-o", "p.ply"],
            "export-splat": ["in", "-o", "s.ply"], "export-dataset": ["in", "-o", "out"],
            "view": ["in"], "eval": ["in", "-o", "out"], "adapt": ["scene", "-o", "a.pt"], "train": [], "bench": []}
# options whose values are not numbers to range-check (text with its own parser, choices)
NOT_NUMERIC = {"--intrinsics", "--point-budget", "--holdout", "--agreement"}


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _options():
    for command, parser in _subparsers().items():
        for action in parser._actions:
            if action.option_strings and action.nargs != 0 and not isinstance(action, argparse._HelpAction):
                yield command, action


def _is_numeric(action: argparse.Action) -> bool:
    if action.option_strings[-1] in NOT_NUMERIC or action.choices is not None:
        return False
    default = action.default[0] if isinstance(action.default, (list, tuple)) and action.default else action.default
    return (action.type in (int, float) or hasattr(action.type, "low") or getattr(action.type, "__name__", "") == "size"
            or (isinstance(default, (int, float)) and not isinstance(default, bool)))


NUMERIC = [(c, a) for c, a in _options() if _is_numeric(a)]
IDS = [f"{c} {a.option_strings[-1]}" for c, a in NUMERIC]


def test_the_walk_finds_the_options():
    assert len({c for c, _ in NUMERIC}) >= 9 and len(NUMERIC) >= 60


@pytest.mark.parametrize("command, action", NUMERIC, ids=IDS)
def test_every_numeric_option_has_a_checked_type(command, action):
    kind = getattr(action.type, "__name__", "")
    assert hasattr(action.type, "low") or kind in ("size", "min_registered_type"), (
        f"{command} {action.option_strings[-1]}: type {action.type!r} has no range; use number_in(kind, low, high)")
    if hasattr(action.type, "low"):
        assert action.type.low is not None and action.type.high is not None


def _bad_values(action: argparse.Action) -> list[str]:
    t = action.type
    if getattr(t, "__name__", "") == "size":
        return ["0x0", "-1x5", "abc", "99999x99999", "nanxnan"]
    if getattr(t, "__name__", "") == "min_registered_type":
        return ["0", "-1", "nan", "abc", "1.5", "1e12"]
    bad = ["abc", "nan", "inf", "-inf", "1e30" if t.kind is float else str(10 ** 30)]
    below = t.low if t.low_open else (t.low - (1 if t.kind is int else 1e-6))
    bad += [str(int(below) if t.kind is int else below), str(int(t.high) + 1 if t.kind is int else t.high * 1.01)]
    if t.low > 0 or t.low_open:
        bad.append("0")
    if t.low >= 0:
        bad.append("-1")
    return bad


CASES = [(c, a, v) for c, a in NUMERIC for v in _bad_values(a)]


@pytest.mark.parametrize("command, action, value", CASES,
                         ids=[f"{c} {a.option_strings[-1]}={v}" for c, a, v in CASES])
def test_bad_values_give_one_line_and_exit_2(capsys, command, action, value):
    option = action.option_strings[-1]
    # OPTION=VALUE: argparse would take "-1" after a space for an option of its own
    argv = [option, "2", value] if action.nargs == 2 else [f"{option}={value}"]
    with pytest.raises(SystemExit) as exc:
        main([command, *REQUIRED[command], *argv])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2
    assert len(err.splitlines()) == 1, err
    # ("-inf" as the second of two values reads as an unknown option: refused, named, without the value)
    assert option in err and (value in err or "WxH" in err or "size" in err or action.nargs == 2), err


@pytest.mark.parametrize("command, action", [(c, a) for c, a in NUMERIC if hasattr(a.type, "low")],
                         ids=[i for i, (c, a) in zip(IDS, NUMERIC, strict=True) if hasattr(a.type, "low")])
def test_the_edges_of_each_range_parse(command, action):
    t = action.type
    lows = [] if t.low_open else [t.low]
    for edge in [*lows, t.high]:
        text = str(int(edge)) if t.kind is int or float(edge).is_integer() else repr(edge)
        value = t(text)
        assert math.isclose(value, edge)
