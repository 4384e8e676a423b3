"""Command-line flags derived from a config dataclass, and the config built back from them.

:func:`add_config_arguments` adds one flag per named field of a dataclass: its help is the field's
docstring (the string literal right under the field, read with :mod:`ast` from the class source),
its default the dataclass default, its ``choices`` the values of a ``Literal`` annotation, a ``bool``
a ``store_true`` switch. :func:`config_from_args` builds the config back from the parsed namespace.

How a field is spelled on the command line comes from its ``field(metadata={...})`` (plain keys, so a
config module needs no argparse), overridable per command with ``overrides={name: {...}}``:

    flags       the option strings, e.g. ``("--memory-budget",)`` (default: ``--field-name``); the dest is
                argparse's, from the first long one, so ``--memory-budget`` reads back from ``args.memory_budget``
    range       ``(low, high)`` of an ``int``/``float`` field: :func:`number_in` checks it at parse time
    low_open    with ``range``: ``(low, high]``
    type        an argparse ``type`` callable instead (e.g. :func:`pipelines.sizes.size_type`)
    check       a function that raises :class:`~pointweave.errors.PointWeaveError` on a bad text; the text is kept
    metavar, nargs, default, help   as in ``add_argument`` (``help`` only as a per-command override)

Bad values are argparse errors, so the CLI's parser prints them as one line and exits 2.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import sys
import textwrap
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, Literal

__all__ = ["add_config_arguments", "config_from_args", "field_docs", "field_dest", "flag_of", "literal_choices",
           "number_in", "seed_type"]


def _fmt(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def number_in(kind, low=None, high=None, low_open: bool = False):
    """An argparse type: ``kind`` (int or float) within ``[low, high]`` (``(low, high]`` with
    ``low_open``); the error names the range and the value, argparse adds the option."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got "
                                             f"{text!r}") from None
        if kind is float and value != value:  # NaN
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}")
        too_low = low is not None and (value <= low if low_open else value < low)
        too_high = high is not None and value > high
        if too_low or too_high:
            lo = "" if low is None else f"{'>' if low_open else '>='} {_fmt(low)}"
            hi = "" if high is None else f"<= {_fmt(high)}"
            raise argparse.ArgumentTypeError(f"must be {' and '.join(x for x in (lo, hi) if x)}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse's "invalid int value" wording
    # the range, for the test that walks every option of every command (tests/cli/test_cli_option_walk.py)
    parse.kind, parse.low, parse.high, parse.low_open = kind, low, high, low_open
    return parse


#: Seeds: what numpy and torch accept everywhere.
SEED_RANGE = (0, 2**32 - 1)
seed_type = number_in(int, *SEED_RANGE)


def _checked_text(check, name: str):
    """An argparse type that runs ``check(text)`` (raising a PointWeaveError on a bad value) and keeps the text."""
    def parse(text: str) -> str:
        from pointweave.errors import PointWeaveError

        try:
            check(text)
        except PointWeaveError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
        return text

    parse.__name__ = name
    return parse


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}``: the string literal right under each annotated field of ``cls`` (and of its
    dataclass bases), dedented, blank lines kept, lines joined with a space."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = next(node for node in tree.body if isinstance(node, ast.ClassDef)).body
        for node, after in zip(body, body[1:], strict=False):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[node.target.id] = " ".join(inspect.cleandoc(after.value.value).split())
    return docs


def _hints(cls: type) -> dict[str, Any]:
    module = sys.modules[cls.__module__]
    return typing.get_type_hints(cls, vars(module))


def _without_none(hint):
    """``X | None`` → ``X``; other hints as they are."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
        return typing.Union[tuple(args)]  # noqa: UP007 - rebuilt from a runtime tuple
    return hint


def literal_choices(hint) -> tuple | None:
    """The values of a ``Literal`` hint (``Literal[...] | None`` too); None for anything else, ``Literal[...] | str``
    included (a named choice or free text, such as a file's path)."""
    hint = _without_none(hint)
    return typing.get_args(hint) if typing.get_origin(hint) is Literal else None


def _spec(field: dataclasses.Field, overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    spec = dict(field.metadata)
    spec.update(overrides or {})
    return spec


def flag_of(field: dataclasses.Field, overrides: Mapping[str, Any] | None = None) -> tuple[str, ...]:
    """The option strings of ``field``: its ``flags`` metadata, else ``--field-name``."""
    flags = _spec(field, overrides).get("flags") or (f"--{field.name.replace('_', '-')}",)
    return (flags,) if isinstance(flags, str) else tuple(flags)


def field_dest(field: dataclasses.Field, overrides: Mapping[str, Any] | None = None) -> str:
    """The namespace attribute the field's flag parses into (argparse's rule: the first long option)."""
    flags = flag_of(field, overrides)
    long = next((f for f in flags if f.startswith("--")), flags[0])
    return long.lstrip("-").replace("-", "_")


def _default(field: dataclasses.Field):
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    raise TypeError(f"field {field.name!r} has no default, so it cannot be an optional flag")


def _kwargs(cls: type, field: dataclasses.Field, overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    spec = _spec(field, overrides)
    hint = _without_none(_hints(cls)[field.name])
    help_text = spec.get("help", field_docs(cls).get(field.name))
    if help_text is None:
        raise TypeError(f"{cls.__name__}.{field.name}: no docstring under the field to use as its help")
    kwargs: dict[str, Any] = {"default": spec.get("default", _default(field)),
                              "help": help_text if "help" in spec else help_text.replace("%", "%%")}
    for key in ("metavar", "nargs"):
        if key in spec:
            kwargs[key] = spec[key]
    if hint is bool:
        kwargs["action"] = "store_true"
        return kwargs
    choices = literal_choices(hint)
    if choices is not None:
        kwargs["choices"] = list(choices)
    elif "type" in spec:
        kwargs["type"] = spec["type"]
    elif "check" in spec:
        kwargs["type"] = _checked_text(spec["check"], field.name)
    elif "range" in spec:
        kind = hint if hint in (int, float) else typing.get_args(hint)[0]  # tuple[int, int] with nargs=2
        kwargs["type"] = number_in(kind, *spec["range"], low_open=spec.get("low_open", False))
    elif hint in (int, float):
        raise TypeError(f"{cls.__name__}.{field.name}: a number flag needs a range (metadata 'range')")
    return kwargs


def _fields(cls: type) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def add_config_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, names: Iterable[str],
                         overrides: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    """Add the flags of the fields ``names`` of the dataclass ``cls`` to ``parser`` (or an argument group), in
    that order; ``overrides`` ``{field: {key: value}}`` replace metadata keys for this command."""
    fields = _fields(cls)
    overrides = overrides or {}
    for name in names:
        field = fields[name]
        parser.add_argument(*flag_of(field, overrides.get(name)), **_kwargs(cls, field, overrides.get(name)))


def config_from_args(cls: type, args: argparse.Namespace, overrides: Mapping[str, Mapping[str, Any]] | None = None,
                     **values):
    """``cls`` from the flags in ``args``: every field whose dest ``args`` has (tuples as tuples), then
    ``values`` (fields with no flag, or read off another one, such as ``progress=not args.quiet``)."""
    overrides = overrides or {}
    hints = _hints(cls)
    kwargs = {}
    for name, field in _fields(cls).items():
        dest = field_dest(field, overrides.get(name))
        if not hasattr(args, dest):
            continue
        value = getattr(args, dest)
        if isinstance(value, list) and typing.get_origin(_without_none(hints[name])) is tuple:
            value = tuple(value)
        kwargs[name] = value
    kwargs.update(values)
    return cls(**kwargs)
