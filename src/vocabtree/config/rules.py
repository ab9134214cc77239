"""How a setting is declared and checked: a field's range rule, its type and range checked at
construction (and by the CLI and the service, from the same rule), defaults read from the
declaration, and configs rebuilt from dicts and changes."""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import types
import typing
from typing import TYPE_CHECKING, Any, TypeVar

from ..errors import ParameterError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

#: Largest image id, seed or count: SQLite's and NumPy's int64.
INT64_MAX = 2**63 - 1

C = TypeVar("C", bound="DataclassInstance")
T = TypeVar("T")


def need(ok: bool, message: str) -> None:
    if not ok:
        raise ParameterError(message)


def rule(default: T, lo: float | None = None, hi: float | None = None) -> T:
    """A config field with default ``default`` whose values must lie in ``[lo, hi]`` (None: no
    bound): the one range rule of that setting, checked at construction and by the CLI's parser
    (:func:`check`)."""
    return dataclasses.field(default=default, metadata={"range": (lo, hi)})


def one_of(default: T, choices: tuple[str, ...], label: str | None = None) -> T:
    """A config field with default ``default`` whose values are ``choices`` (or None, where its
    type allows): the one list of them, checked at construction, offered by the CLI's options
    and the service's parameters (:func:`choices_of`); ``label`` names it in messages."""
    return dataclasses.field(default=default, metadata={"choices": tuple(choices), "label": label})


def choices_of(cls: type, name: str) -> tuple[str, ...] | None:
    """The choices of field ``name`` (:func:`one_of`), or None for a field without a list."""
    return _fields(cls)[name].metadata.get("choices")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _kinds(hint: Any) -> tuple[Any, ...]:
    """The alternatives of a type hint (``int | None`` -> int, NoneType)."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        return typing.get_args(hint)
    return (hint,)


def _of_kind(value: Any, kind: Any) -> bool:
    if kind is type(None):
        return value is None
    if kind is bool:
        return isinstance(value, bool) or type(value).__name__ == "bool_"  # NumPy's too
    if kind is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if typing.get_origin(kind) is tuple:
        inner = typing.get_args(kind)[0]
        return isinstance(value, tuple) and all(_of_kind(v, inner) for v in value)
    return isinstance(value, kind)


def _kind_name(kinds: tuple[Any, ...]) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false",
             type(None): "none"}
    return " or ".join(names.get(k, getattr(k, "__name__", str(k))) for k in kinds)


def check(cls: type, name: str, value: Any) -> None:
    """Raise :class:`ParameterError` unless ``value`` is of field ``name``'s type and within its
    :func:`rule` (floats must also be finite)."""
    kinds = _kinds(_hints(cls)[name])
    if not any(_of_kind(value, k) for k in kinds):
        raise ParameterError(f"{name} must be {_kind_name(kinds)} (got {value!r})")
    meta = _fields(cls)[name].metadata
    if "choices" in meta and value is not None:
        choice(meta["label"] or name, value, meta["choices"])
    if value is None or not isinstance(value, numbers.Real):
        return
    if not math.isfinite(value):
        raise ParameterError(f"{name} must be a finite number (got {value})")
    lo, hi = rule_of(cls, name)
    value = typing.cast(float, value)
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        if hi == INT64_MAX and lo is not None and value < lo:
            hi = None  # "in 1..9223372036854775807" says nothing more
        want = f"in {_shown(lo)}..{_shown(hi)}" if lo is not None and hi is not None else \
            f">= {_shown(lo)}" if lo is not None else f"<= {_shown(hi)}"
        raise ParameterError(f"{name} must be {want} (got {_shown(value)})")


def _shown(x: object) -> str:
    return str(int(x)) if isinstance(x, numbers.Integral) else f"{x:g}"


def kind_of_field(cls: type, name: str) -> Any:
    """The type of field ``name`` without its ``None`` (``int | None`` -> int)."""
    kinds = [k for k in _kinds(_hints(cls)[name]) if k is not type(None)]
    return kinds[0] if len(kinds) == 1 else None


def rule_of(cls: type, name: str) -> tuple[float | None, float | None]:
    """The ``(lo, hi)`` range of field ``name`` (None: unbounded), e.g. for HTTP parameters."""
    return _fields(cls)[name].metadata.get("range", (None, None))


def checked_fields(config: object) -> None:
    """Check every field of a config object against its type and rule."""
    for f in dataclasses.fields(config):  # type: ignore[arg-type]
        check(type(config), f.name, getattr(config, f.name))


def choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    need(value in choices, f"unknown {name} {value!r} (choose from {choices})")


def default(cls: type, name: str) -> Any:
    """The default of field ``name`` of config class ``cls`` (what the CLI shows and uses)."""
    f = _fields(cls)[name]
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


@functools.cache
def _fields(cls: type) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def from_dict(cls: type[C], d: dict) -> C:
    """A config from a dict, ignoring keys it does not know (headers of other versions)."""
    return cls(**{k: d[k] for k in _fields(cls) if k in d})


def updated(config: C | None, cls: type[C], changes: dict) -> C:
    """``config`` (or the defaults of ``cls``) with the non-None ``changes`` applied: ``config``
    itself when none changes it (a change to the value a field has, of the same type, is none),
    so that a per-query call builds and checks no object (0.4 ms a query with a QueryConfig)."""
    base = config if config is not None else _defaults(cls)
    changes = {k: v for k, v in changes.items() if v is not None}
    unknown = set(changes) - set(_fields(cls))
    need(not unknown, f"unknown {cls.__name__} setting(s): {', '.join(sorted(unknown))}")
    changes = {k: v for k, v in changes.items() if not _same(getattr(base, k), v)}
    return dataclasses.replace(base, **changes) if changes else base


def _same(a: object, b: object) -> bool:
    """Whether setting a field of value ``a`` to ``b`` changes nothing (same type, equal)."""
    return type(a) is type(b) and isinstance(a, (bool, int, float, str, tuple)) and a == b


@functools.cache
def _defaults(cls: type[C]) -> C:
    """The default instance of a config class (every one is frozen: one is shared)."""
    return cls()
