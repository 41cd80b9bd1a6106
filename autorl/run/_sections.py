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
* :func:`read_yaml` — a safe YAML load with one-line errors (bad UTF-8, bad YAML, a repeated key);
* :class:`DatasetSpec` — the ``dataset:`` section both specs share (path + collect).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, GetCoreSchemaHandler, ValidationError, model_validator
from pydantic_core import PydanticCustomError, core_schema

from autorl.data import DataSource
from autorl.errors import ConfigError, SpecError
from autorl.run._spec import CollectConfig

__all__ = [
    "CONFIG_FIELD",
    "ConfigSection",
    "DatasetSpec",
    "config_error",
    "format_errors",
    "read_yaml",
    "validate_model",
]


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


class _DuplicateKeyError(yaml.YAMLError):
    """A mapping repeats a key (YAML requires unique keys; PyYAML would silently keep the last)."""

    def __init__(self, key: str, line: int, where: str) -> None:
        super().__init__(f"line {line}: duplicate key {key!r} {where}")


_MERGE_TAG = "tag:yaml.org,2002:merge"


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key repeated in any mapping, at any depth.

    The composed node tree is walked before construction, so the error names the key, its
    line and the key path of the mapping that repeats it. Merge keys (``<<``) may still
    override merged values, as YAML allows.
    """

    def get_single_data(self) -> Any:
        node = self.get_single_node()
        if node is None:
            return None
        _check_unique_keys(node)
        return self.construct_document(node)


def _check_unique_keys(root: yaml.Node) -> None:
    stack: list[tuple[yaml.Node, str]] = [(root, "")]
    visited: set[int] = set()
    while stack:
        node, path = stack.pop()
        if id(node) in visited:  # an alias: checked where its anchor is
            continue
        visited.add(id(node))
        if isinstance(node, yaml.MappingNode):
            seen: set[tuple[str, str]] = set()
            for key_node, value_node in node.value:
                if key_node.tag == _MERGE_TAG:
                    stack.append((value_node, path))
                    continue
                if isinstance(key_node, yaml.ScalarNode):
                    ident = (key_node.tag, key_node.value)
                    if ident in seen:
                        where = f"in {path}" if path else "at the top level"
                        raise _DuplicateKeyError(key_node.value, key_node.start_mark.line + 1, where)
                    seen.add(ident)
                    child = f"{path}.{key_node.value}" if path else str(key_node.value)
                else:
                    child = path
                stack.append((value_node, child))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((item, f"{path}[{i}]") for i, item in enumerate(node.value))


M = TypeVar("M", bound=BaseModel)


def validate_model(
    model: type[M],
    data: dict[str, Any],
    *,
    source: str,
    base_dir: str | None,
    hidden: Callable[[str], bool],
    messages: Mapping[str, Callable[[dict[str, Any]], str]],
) -> M:
    """``model.model_validate(data)`` (with ``base_dir`` set when given), errors as one :class:`SpecError` line."""
    if base_dir is not None:
        data = {**data, "base_dir": base_dir}
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise SpecError(f"{source}: {format_errors(exc, hidden=hidden, messages=messages)}") from None


def read_yaml(path: str | os.PathLike[str], *, what: str) -> tuple[Path, Any]:
    """Load a YAML spec file safely; every problem is a one-line :class:`SpecError`.

    Refuses a missing file, text that is not UTF-8 (names the first bad byte), bad YAML
    (names the line), and a key repeated in any mapping
    (``spec.yaml: line 12: duplicate key 'delta' in latent``). No arbitrary objects are
    constructed (a ``yaml.SafeLoader``).
    """
    p = Path(path)
    if not p.is_file():
        raise SpecError(f"{p}: no such {what}")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SpecError(f"{p}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SpecError(
            f"{p}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); save the file as UTF-8"
        ) from None
    try:
        return p, yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader subclass
    except _DuplicateKeyError as exc:
        raise SpecError(f"{p}: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise SpecError(f"{p}: not valid YAML{where}") from None


class DatasetSpec(BaseModel):
    """A spec's D_full: a path, collected there first (``collect``) when the file is missing, or
    converted there once from a local Minari dataset (``minari: ID``) or a d3rlpy file (``d3rlpy: PATH``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    path: str | None = None
    """HDF5 file (each spec has its own default); for ``minari``/``d3rlpy``, where the conversion is cached."""
    collect: Annotated[CollectConfig | None, ConfigSection(CollectConfig, nullable=True)] = None
    """How to collect it if the file is missing (:class:`~autorl.run.CollectConfig`; omit to require the file)."""
    minari: str | None = None
    """A Minari dataset id in local storage (``MINARI_DATASETS_PATH``); never downloaded."""
    d3rlpy: str | None = None
    """A d3rlpy MDPDataset file (``dataset.dump(path)``)."""
    fingerprint: str | None = Field(default=None, pattern=r"^[0-9a-f]{64}$")
    """The sha256 the file must have (``autorl dataset info`` prints it), e.g. for a dataset committed
    beside its spec: a file that differs is refused, and one collected anew must come out equal."""

    @model_validator(mode="after")
    def _one_source(self) -> DatasetSpec:
        given = [k for k in ("collect", "minari", "d3rlpy") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"dataset: give one of collect, minari, d3rlpy (got {', '.join(given)})")
        return self

    @property
    def source(self) -> DataSource | None:
        if self.minari is not None:
            return DataSource(kind="minari", ref=self.minari)
        if self.d3rlpy is not None:
            return DataSource(kind="d3rlpy", ref=self.d3rlpy)
        return None
