"""Typed JSON records: the values of a dict checked against the annotations of the dataclass it is read into.

A record read back from JSON (a checkpoint's metadata) can hold anything: ``check_field_types`` refuses a value of
the wrong type with a ``ValueError`` naming the field, before the dataclass is built and before anything computes
with it (a string for an integer would otherwise surface as a ``TypeError`` deep in a model). Integers are
numbers; a bool is neither; a float must be finite; JSON lists must already be tuples where a tuple is annotated.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Mapping
from typing import Any


def check_field_types(kind, values: Mapping[str, Any], where: str) -> None:
    """Every entry of ``values`` (fields of dataclass ``kind``; unknown names are the caller's to refuse) is of its
    annotated type; otherwise ``ValueError("<where>.<field> must be <type>, got <value>")``."""
    hints = typing.get_type_hints(kind)
    for name, value in values.items():
        if name in hints and not _is(hints[name], value):
            raise ValueError(f"{where}.{name} must be {_type_name(hints[name])}, got {value!r}")


def _type_name(hint) -> str:
    if hint is int:
        return "an integer"
    if hint is float:
        return "a finite number"
    if hint is str:
        return "a string"
    if hint is bool:
        return "true or false"
    if dataclasses.is_dataclass(hint):
        return f"a {hint.__name__} dict"
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        return " or ".join("null" if a is type(None) else _type_name(a) for a in args)
    if typing.get_origin(hint) is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list, each {_type_name(args[0])}"
        return f"a list of {len(args)} ({', '.join(_type_name(a) for a in args)})"
    return str(hint)


def _is(hint, v) -> bool:
    """Whether the JSON value ``v`` (lists already tuples) is of the annotated type ``hint``."""
    if hint is int:
        return isinstance(v, numbers.Integral) and not isinstance(v, bool)
    if hint is float:  # an integer is a number (JSON writes 1.0 as 1 in places); a bool, NaN or infinity is not
        return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
    if hint in (str, bool):
        return isinstance(v, hint)
    if dataclasses.is_dataclass(hint):
        return isinstance(v, hint)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        return any(v is None if a is type(None) else _is(a, v) for a in args)
    if origin is tuple:
        if not isinstance(v, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_is(args[0], x) for x in v)
        return len(v) == len(args) and all(_is(a, x) for a, x in zip(args, v))
    return True  # (an annotation this check does not know: the constructor's own checks)
