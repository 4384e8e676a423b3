"""The one ``WxH`` parser (:mod:`pipelines.sizes`): every spelling it takes round-trips, every bad
one is a one-line :class:`~pipelines.sizes.SizeError` (a user error the CLI prints, exit 2)."""

from __future__ import annotations

import argparse

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipelines.sizes import MAX_SIDE, SizeError, parse_size, size_type
from pointweave.errors import PointWeaveError

sides = st.integers(2, MAX_SIDE)


@given(sides, sides, st.sampled_from(["x", "X", "×"]))
def test_width_by_height_round_trips(width, height, sep):
    assert parse_size(f"{width}{sep}{height}") == (height, width)


@given(sides)
def test_a_single_number_is_square_only_where_allowed(n):
    assert parse_size(str(n), square=True) == (n, n)
    with pytest.raises(SizeError, match="WIDTHxHEIGHT"):
        parse_size(str(n))


@pytest.mark.parametrize("bad", ["", "x", "ax2", "2x", "1.5x2", "2x2x2", "-4x4", "0x10", "1x1",
                                 f"{MAX_SIDE + 1}x2", "nanxnan"])
def test_bad_sizes_are_one_line_user_errors(bad):
    with pytest.raises(SizeError, match="size") as err:
        parse_size(bad)
    assert isinstance(err.value, PointWeaveError) and "\n" not in str(err.value)


@given(st.integers(1, 64).map(lambda k: 8 * k), st.integers(1, 64).map(lambda k: 8 * k + 4))
def test_multiple_and_minimum(good, odd):
    assert parse_size(f"{good}x{good}", minimum=8, multiple=8) == (good, good)
    with pytest.raises(SizeError, match="multiples of 8"):
        parse_size(f"{odd}x{good}", minimum=8, multiple=8)
    with pytest.raises(SizeError, match="between"):
        parse_size(f"{good}x{good}", minimum=good + 1)


def test_size_type_is_an_argparse_error():
    parser = argparse.ArgumentParser(exit_on_error=False)
    parser.add_argument("--size", type=size_type(minimum=16, multiple=8))
    assert parser.parse_args(["--size", "64x32"]).size == (32, 64)
    with pytest.raises(argparse.ArgumentError, match="multiples of 8"):
        parser.parse_args(["--size", "60x32"])
