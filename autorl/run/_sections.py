"""YAML spec sections that validate *into* the stages' own configs (one config system).

A study spec and a reproduction spec describe runs, and every part of a run already has one
frozen config with its own validation (``DistillConfig``, ``CVAEConfig``, ``PolicyConfig``,
``EvaluationConfig``, ``CollectConfig``). The spec schemas therefore do not re-describe them:

* :class:`ConfigSection` — a section whose keys are a config's fields; pydantic hands the
  mapping to the config's constructor, so the config's own rules apply, and the result *is*
  that config;
* (the study's searchable sections use :func:`config_error` the same way, see
  :func:`autorl.study.space_section`);
* :func:`format_errors` — one line for a pydantic error, with the key path of every problem.
  A :class:`~autorl.errors.ConfigError` is re-pathed under the section's key from its
  attributes (``distill.k: must be an integer ≥ 1, got 0``); no message is parsed;
* :func:`read_yaml` — ``yaml.safe_load`` with one-line errors;
* :class:`DatasetSpec` — the ``dataset:`` section both specs share (path + collect).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import BaseModel, ConfigDict, GetCoreSchemaHandler, ValidationError
from pydantic_core import PydanticCustomError, core_schema

from autorl.errors import ConfigError, SpecError
from autorl.run._spec import CollectConfig

__all__ = ["CONFIG_FIELD", "ConfigSection", "DatasetSpec", "config_error", "format_errors", "read_yaml"]


CONFIG_FIELD = "config_field"
"""pydantic error type of a :class:`ConfigError` raised inside a section (ctx: field, message)."""


def config_error(exc: ConfigError, *, field: str | None = None) -> PydanticCustomError:
    """A pydantic error for ``exc`` that :func:`format_errors` paths under the section's key."""
    return PydanticCustomError(CONFIG_FIELD, "{message}", {"field": field or exc.field, "message": exc.detail})


def _fields(cls: type[Any]) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


class ConfigSection:
    """``Annotated`` metadata making a spec field validate into ``cls`` (a stage's frozen config).

    Args:
        cls: the stage's config dataclass.
        include: the only fields the section may set (default: all).
        exclude: fields the section may not set (they come from elsewhere in the spec).
        defaults: values for fields the section leaves out (before the config's defaults).
        nullable: ``null`` in the YAML means ``None`` (e.g. no distillation), not the defaults.

    Use as ``distill: Annotated[DistillConfig, ConfigSection(DistillConfig)]``. The field's value
    is the config itself; it dumps as the fields the section may set.
    """

    def __init__(
        self,
        cls: type[Any],
        *,
        include: Sequence[str] | None = None,
        exclude: Sequence[str] = (),
        defaults: Mapping[str, Any] | None = None,
        nullable: bool = False,
    ) -> None:
        self.cls = cls
        self.allowed = [n for n in _fields(cls) if n not in exclude and (include is None or n in include)]
        self.defaults = dict(defaults or {})
        self.nullable = nullable

    def validate(self, value: Any) -> Any:
        if isinstance(value, self.cls):
            return value
        if value is None:
            if self.nullable:
                return None
            value = {}
        if not isinstance(value, Mapping):
            raise PydanticCustomError(
                CONFIG_FIELD, "{message}", {"field": "", "message": f"must be a mapping, got {type(value).__name__}"}
            )
        if "schema" in value and value["schema"] != self.cls(**self.defaults).to_dict().get("schema"):
            raise PydanticCustomError(
                CONFIG_FIELD,
                "{message}",
                {"field": "schema", "message": f"must be this autorl's layout, got {value['schema']!r}"},
            )
        unknown = [k for k in value if k not in self.allowed and k != "schema"]
        if unknown:
            raise PydanticCustomError(
                CONFIG_FIELD,
                "{message}",
                {"field": str(unknown[0]), "message": f"unknown key; known: {', '.join(self.allowed)}"},
            )
        body = {**self.defaults, **{k: v for k, v in value.items() if k != "schema"}}
        body = {k: tuple(v) if isinstance(v, list) else v for k, v in body.items()}
        try:
            return self.cls(**body)
        except ConfigError as exc:
            raise config_error(exc) from None

    def dump(self, config: Any) -> dict[str, Any] | None:
        if config is None:
            return None
        d: dict[str, Any] = config.to_dict()
        return {k: v for k, v in d.items() if k in self.allowed}

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate, serialization=core_schema.plain_serializer_function_ser_schema(self.dump)
        )


def format_errors(
    exc: ValidationError,
    *,
    hidden: Callable[[str], bool],
    messages: Mapping[str, Callable[[dict[str, Any]], str]],
) -> str:
    """One line for a pydantic error: ``<key path>: <message>`` per problem, joined by ``; ``.

    Args:
        exc: the validation error.
        hidden: location parts that are not keys (pydantic's union/validator tags) to leave out.
        messages: error type → message built from the error's ``ctx``; other types keep
            pydantic's message without its ``Value error, `` prefix.
    """
    parts = []
    for err in exc.errors():
        loc = [str(x) for x in err["loc"] if not (isinstance(x, str) and hidden(x))]
        ctx = err.get("ctx", {})
        if err["type"] == CONFIG_FIELD:
            if ctx.get("field"):
                loc.append(str(ctx["field"]))
            msg = str(ctx["message"])
        else:
            make = messages.get(err["type"])
            msg = make(ctx) if make else str(err["msg"]).removeprefix("Value error, ")
        path = ".".join(loc)
        parts.append(f"{path}: {msg}" if path else msg)  # model validators name the key path themselves
    return "; ".join(dict.fromkeys(parts))


def read_yaml(path: str | os.PathLike[str], *, what: str) -> tuple[Path, Any]:
    """``yaml.safe_load`` a spec file; a missing file or bad YAML is a one-line :class:`SpecError`."""
    p = Path(path)
    if not p.is_file():
        raise SpecError(f"{p}: no such {what}")
    try:
        return p, yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise SpecError(f"{p}: not valid YAML{where}") from None


class DatasetSpec(BaseModel):
    """A spec's D_full: a path, collected there first (``collect``) when the file is missing."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    path: str | None = None
    """HDF5 file (each spec has its own default)."""
    collect: Annotated[CollectConfig | None, ConfigSection(CollectConfig, nullable=True)] = None
    """How to collect it if the file is missing (:class:`~autorl.run.CollectConfig`; omit to require the file)."""
