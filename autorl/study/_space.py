"""Search-space values as plain data: a fixed value or an Optuna distribution.

In a study spec every searchable setting is either a literal (``delta: 0.06``) or a mapping
that names an Optuna distribution (``{type: float, low: 1e-5, high: 1e-3, log: true}``,
``{type: int, low: 1, high: 4}``, ``{type: categorical, choices: [0.03, 0.1]}``). Parameter
names equal config field names, so ``PolicyConfig(**study.best_params)`` works.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Annotated, Any, Literal

import optuna
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

from autorl.errors import ConfigError
from autorl.run._sections import CONFIG_FIELD, config_error

__all__ = [
    "CategoricalParam",
    "FloatParam",
    "IntParam",
    "Param",
    "ParamValue",
    "is_searched",
    "space_section",
    "suggest",
    "values_of",
]

Scalar = float | int | str | bool | None


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FloatParam(_Frozen):
    """``trial.suggest_float(name, low, high, log=log, step=step)``."""

    type: Literal["float"]
    low: float
    high: float
    log: bool = False
    step: float | None = None

    @model_validator(mode="after")
    def _check(self) -> FloatParam:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be below high ({self.high})")
        if self.log and self.low <= 0:
            raise ValueError("log scale needs low > 0")
        if self.log and self.step is not None:
            raise ValueError("step and log cannot be combined")
        return self


class IntParam(_Frozen):
    """``trial.suggest_int(name, low, high, step=step, log=log)``."""

    type: Literal["int"]
    low: int
    high: int
    step: int = 1
    log: bool = False

    @model_validator(mode="after")
    def _check(self) -> IntParam:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be below high ({self.high})")
        if self.log and self.low <= 0:
            raise ValueError("log scale needs low > 0")
        if self.step < 1:
            raise ValueError("step must be ≥ 1")
        return self


class CategoricalParam(_Frozen):
    """``trial.suggest_categorical(name, choices)``."""

    type: Literal["categorical"]
    choices: list[Scalar] = Field(min_length=1)


Param = Annotated[FloatParam | IntParam | CategoricalParam, Field(discriminator="type")]
_PARAM: TypeAdapter[Any] = TypeAdapter(Param)


def _parse(value: Any) -> Any:
    """A mapping must be a distribution; anything else is a literal."""
    if isinstance(value, (FloatParam, IntParam, CategoricalParam)):
        return value
    if isinstance(value, dict):
        try:
            return _PARAM.validate_python(value)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(x) for x in err["loc"][1:] if x not in ("float", "int", "categorical"))
            msg = str(err["msg"]).removeprefix("Value error, ")
            if err["type"] == "union_tag_invalid":
                msg = "a distribution needs type: float | int | categorical"
            elif err["type"] == "extra_forbidden":
                msg = "unknown key in distribution"
            raise ValueError(f"{loc + ': ' if loc else ''}{msg}") from None
    if isinstance(value, (int, float, str, bool, list)) or value is None:
        return value
    raise ValueError(f"expected a value or a distribution mapping, got {type(value).__name__}")


ParamValue = Annotated[Any, BeforeValidator(_parse)]
"""A literal value or a distribution (a mapping with ``type``)."""


def is_searched(value: object) -> bool:
    return isinstance(value, (FloatParam, IntParam, CategoricalParam))


def values_of(value: object) -> list[Any]:
    """The values a setting can take that bound its range: the literal, the bounds, or the choices."""
    if isinstance(value, (FloatParam, IntParam)):
        return [value.low, value.high]
    if isinstance(value, CategoricalParam):
        return list(value.choices)
    return [value]


def suggest(trial: optuna.Trial, name: str, value: object) -> Any:
    """Ask ``trial`` for ``name`` when ``value`` is a distribution; return literals unchanged."""
    if isinstance(value, FloatParam):
        return trial.suggest_float(name, value.low, value.high, log=value.log, step=value.step)
    if isinstance(value, IntParam):
        return trial.suggest_int(name, value.low, value.high, step=value.step, log=value.log)
    if isinstance(value, CategoricalParam):
        return trial.suggest_categorical(name, value.choices)
    return value


def space_section(*owners: tuple[type[Any], Sequence[str] | None]) -> AfterValidator:
    """``Annotated`` metadata checking a ``dict[str, ParamValue]`` section against configs.

    Args:
        owners: ``(config class, field names or None for all)`` pairs; a key belongs to the
            first owner that has it.

    The literals are checked together (so cross-field rules apply), then every value each
    searched key can take, on top of the literals.
    """
    known: dict[str, type[Any]] = {}
    for cls, names in owners:
        for n in names if names is not None else [f.name for f in dataclasses.fields(cls)]:
            known.setdefault(n, cls)

    def check(section: dict[str, Any]) -> dict[str, Any]:
        for name in section:
            if name not in known:
                raise PydanticCustomError(
                    CONFIG_FIELD,
                    "{message}",
                    {"field": str(name), "message": f"unknown parameter; known: {', '.join(sorted(known))}"},
                )
        literals = {n: v for n, v in section.items() if not is_searched(v)}
        by_owner: dict[type[Any], dict[str, Any]] = {}
        for n, v in literals.items():
            by_owner.setdefault(known[n], {})[n] = tuple(v) if isinstance(v, list) else v
        for cls, body in by_owner.items():
            try:
                cls(**body)
            except ConfigError as exc:
                raise config_error(exc) from None
        for name, value in section.items():
            if not is_searched(value):
                continue
            cls = known[name]
            for candidate in values_of(value):
                try:
                    cls(**{**by_owner.get(cls, {}), name: candidate})
                except ConfigError as exc:
                    raise config_error(exc, field=name) from None
        return section

    return AfterValidator(check)
