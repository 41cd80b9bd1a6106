"""One validator for every frozen config: one message format, one error type.

Every config of every stage (``DistillConfig``, ``CVAEConfig``, ``PolicyConfig``,
``EvaluationConfig``, ``RunSpec``, …) validates its fields on construction through these
functions and raises :class:`~autorl.errors.ConfigError`, whose message is always
``Owner.field: must be …, got …``. The error carries ``owner``, ``field``, ``problem`` and
``value`` as attributes, so a YAML spec re-paths it under its own key
(``distill.k: must be an integer ≥ 1, got 0``) without parsing the message.

Lives at the bottom of the house (imports only :mod:`autorl.errors` and numpy).

Example:
    >>> number("DistillConfig", "alpha", 0.0, gt=0, le=1)
    Traceback (most recent call last):
    ...
    autorl.errors.ConfigError: DistillConfig.alpha: must be in (0, 1], got 0.0
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

import numpy as np

from autorl.errors import ConfigError

__all__ = ["choice", "flag", "from_dict", "number", "optional_number", "positive_ints", "rule", "store_floats"]

T = TypeVar("T")


def _bound(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def rule(
    *,
    integer: bool = False,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> str:
    """The ``must be …`` phrase of a range, e.g. ``must be in (0, 1]`` or ``must be an integer ≥ 1``.

    Example:
        >>> rule(integer=True, ge=1), rule(gt=0, le=1), rule(ge=0)
        ('must be an integer ≥ 1', 'must be in (0, 1]', 'must be a number ≥ 0')
    """
    kind = "an integer" if integer else "a number"
    lo = (f"({_bound(gt)}" if gt is not None else None) or (f"[{_bound(ge)}" if ge is not None else None)
    hi = (f"{_bound(lt)})" if lt is not None else None) or (f"{_bound(le)}]" if le is not None else None)
    if lo is not None and hi is not None:
        return f"must be {'an integer ' if integer else ''}in {lo}, {hi}"
    if gt is not None:
        return f"must be {kind} > {_bound(gt)}"
    if ge is not None:
        return f"must be {kind} ≥ {_bound(ge)}"
    if lt is not None:
        return f"must be {kind} < {_bound(lt)}"
    if le is not None:
        return f"must be {kind} ≤ {_bound(le)}"
    return f"must be {kind}"


def number(
    owner: str,
    field: str,
    value: Any,
    *,
    integer: bool = False,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> Any:
    """Check a finite number (no bools, no strings) within the given bounds; return it unchanged."""
    phrase = rule(integer=integer, gt=gt, ge=ge, lt=lt, le=le)
    ints = (int, np.integer)
    is_num = isinstance(value, ints) if integer else isinstance(value, (*ints, float, np.floating))
    if isinstance(value, (bool, np.bool_)) or not is_num:
        raise ConfigError(owner, field, phrase, value)
    try:
        v = float(value)
    except OverflowError:  # an int beyond float range: compare it as an int
        v = math.inf if value > 0 else -math.inf
    else:
        if not math.isfinite(v):
            raise ConfigError(owner, field, phrase, value)
    if (gt is not None and not v > gt) or (ge is not None and not v >= ge):
        raise ConfigError(owner, field, phrase, value)
    if (lt is not None and not v < lt) or (le is not None and not v <= le):
        raise ConfigError(owner, field, phrase, value)
    return value


def optional_number(owner: str, field: str, value: Any, **bounds: Any) -> Any:
    """:func:`number`, or ``None``; the message says ``or None``."""
    if value is None:
        return None
    try:
        return number(owner, field, value, **bounds)
    except ConfigError as exc:
        raise ConfigError(owner, field, f"{exc.problem} or None", value) from None


def choice(owner: str, field: str, value: Any, choices: Iterable[Any]) -> Any:
    """Check that ``value`` is one of ``choices``."""
    options = tuple(choices)
    if isinstance(value, bool) or value not in options:
        raise ConfigError(owner, field, f"must be one of {', '.join(map(str, options))}", value)
    return value


def flag(owner: str, field: str, value: Any) -> bool:
    """Check a bool."""
    if not isinstance(value, bool):
        raise ConfigError(owner, field, "must be true or false", value)
    return value


def positive_ints(owner: str, field: str, value: Any) -> tuple[int, ...]:
    """A non-empty sequence of integers ≥ 1, returned as a tuple."""
    ok = isinstance(value, (list, tuple)) and len(value) > 0
    ok = ok and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in value)
    if not ok:
        raise ConfigError(owner, field, "must be a non-empty list of integers ≥ 1", value)
    return tuple(value)


def store_floats(obj: object, names: Iterable[str]) -> None:
    """Store ints given for float fields of a frozen dataclass as floats (YAML and Optuna give ``1``)."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, int) and not isinstance(value, bool):
            object.__setattr__(obj, name, float(value))


def from_dict(cls: type[T], data: Mapping[str, Any], *, schema: int) -> T:
    """Rebuild a config dataclass from ``to_dict`` output: the schema must match, unknown keys are named."""
    import dataclasses

    owner = cls.__name__
    body = dict(data)
    found = body.pop("schema", schema)
    if found != schema:
        raise ConfigError(owner, "schema", f"must be {schema} (this autorl's layout)", found)
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(body) - known)
    if unknown:
        raise ConfigError(owner, unknown[0], f"unknown field; known: {', '.join(sorted(known))}")
    return cls(**body)
