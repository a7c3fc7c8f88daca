"""Declarative schemas of the LeRobot metadata files, checked value by value.

A schema maps each field name to a `Field`: the `Kind` of value it must hold (a predicate
plus the words for it) and whether it is required. Each entry of `features` follows
`FEATURE_SCHEMA`. `validate` raises a `DatasetError` naming the file, the field, the
value found and what was expected.

>>> validate({"fps": "10"}, {"fps": Field(POSITIVE_INT)}, "meta/info.json")
Traceback (most recent call last):
...
manipagents.data.errors.DatasetError: meta/info.json: field 'fps' is '10' (str); expected a positive ...
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from .errors import DatasetError

__all__ = [
    "Kind",
    "Field",
    "Schema",
    "validate",
    "nullable",
    "STRING",
    "NON_EMPTY_STRING",
    "POSITIVE_INT",
    "NON_NEGATIVE_INT",
    "NON_NEGATIVE_NUMBER",
    "OBJECT",
    "STRING_LIST",
    "INFO_SCHEMA",
    "FEATURE_SCHEMA",
    "EPISODE_LINE_SCHEMA",
    "TASK_LINE_SCHEMA",
    "EPISODE_STATS_LINE_SCHEMA",
]


@dataclass(frozen=True)
class Kind:
    """A kind of JSON value: `accepts(value)` says whether `value` is one; `expected`
    describes it in error messages."""

    expected: str
    accepts: Callable[[Any], bool]


@dataclass(frozen=True)
class Field:
    """One field of a schema: the kind of value it holds and whether it must be present."""

    kind: Kind
    required: bool = True


Schema = Mapping[str, Field]


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return _is_int(v) or isinstance(v, numbers.Real) and not isinstance(v, bool)


def nullable(kind: Kind) -> Kind:
    """`kind` or JSON `null`."""
    return Kind(f"{kind.expected} or null", lambda v: v is None or kind.accepts(v))


STRING = Kind("a string", lambda v: isinstance(v, str))
NON_EMPTY_STRING = Kind("a non-empty string", lambda v: isinstance(v, str) and v != "")
POSITIVE_INT = Kind("a positive integer", lambda v: _is_int(v) and v > 0)
NON_NEGATIVE_INT = Kind("a non-negative integer", lambda v: _is_int(v) and v >= 0)
NON_NEGATIVE_NUMBER = Kind("a non-negative number", lambda v: _is_number(v) and v >= 0)
OBJECT = Kind("an object", lambda v: isinstance(v, dict))
STRING_LIST = Kind("a list of strings", lambda v: isinstance(v, list) and all(isinstance(s, str) for s in v))
_SHAPE = Kind(
    "a list of non-negative integers",
    lambda v: isinstance(v, (list, tuple)) and all(NON_NEGATIVE_INT.accepts(s) for s in v),
)
_NAMES = Kind("null, a list or an object", lambda v: v is None or isinstance(v, (list, tuple, dict)))
_FEATURES = Kind(
    "a non-empty object of feature name -> {dtype, shape, names}",
    lambda v: isinstance(v, dict) and bool(v),
)

FEATURE_SCHEMA: Schema = {
    "dtype": Field(NON_EMPTY_STRING),
    "shape": Field(_SHAPE),
    "names": Field(_NAMES, required=False),
    "info": Field(nullable(OBJECT), required=False),
    "video_info": Field(nullable(OBJECT), required=False),
}

INFO_SCHEMA: Schema = {
    "codebase_version": Field(STRING),
    "fps": Field(POSITIVE_INT),
    "features": Field(_FEATURES),
    "total_episodes": Field(NON_NEGATIVE_INT),
    "total_frames": Field(NON_NEGATIVE_INT),
    "total_tasks": Field(NON_NEGATIVE_INT, required=False),
    "total_videos": Field(NON_NEGATIVE_INT, required=False),
    "total_chunks": Field(NON_NEGATIVE_INT, required=False),
    "chunks_size": Field(POSITIVE_INT, required=False),
    "data_files_size_in_mb": Field(nullable(NON_NEGATIVE_NUMBER), required=False),
    "video_files_size_in_mb": Field(nullable(NON_NEGATIVE_NUMBER), required=False),
    "data_path": Field(nullable(NON_EMPTY_STRING), required=False),
    "video_path": Field(nullable(NON_EMPTY_STRING), required=False),
    "robot_type": Field(nullable(STRING), required=False),
    "splits": Field(nullable(OBJECT), required=False),
}

EPISODE_LINE_SCHEMA: Schema = {
    "episode_index": Field(NON_NEGATIVE_INT),
    "length": Field(NON_NEGATIVE_INT),
    "tasks": Field(nullable(STRING_LIST), required=False),
}
TASK_LINE_SCHEMA: Schema = {"task_index": Field(NON_NEGATIVE_INT), "task": Field(STRING)}
EPISODE_STATS_LINE_SCHEMA: Schema = {"episode_index": Field(NON_NEGATIVE_INT), "stats": Field(OBJECT)}


def validate(value: Any, schema: Schema, where: str, *, prefix: str = "") -> None:
    """Check the JSON object `value` against `schema`; `where` names the file (and line).

    Fields the schema does not list are allowed. Raises `DatasetError` naming `where`,
    the field (dotted from the top, e.g. `features.action.shape`), the value found and
    the kind expected.
    """
    if not isinstance(value, dict):
        what = f"field {prefix[:-1]!r}" if prefix else "the content"
        raise DatasetError(f"{where}: {what} is {_show(value)}; expected a JSON object")
    missing = [prefix + name for name, f in schema.items() if f.required and name not in value]
    if missing:
        raise DatasetError(f"{where}: missing required field(s) {missing}")
    for name, f in schema.items():
        if name not in value:
            continue
        item = value[name]
        if not f.kind.accepts(item):
            raise DatasetError(f"{where}: field {prefix + name!r} is {_show(item)}; expected {f.kind.expected}")


def _show(value: Any) -> str:
    text = repr(value)
    return f"{text[:57]}... ({type(value).__name__})" if len(text) > 60 else f"{text} ({type(value).__name__})"
