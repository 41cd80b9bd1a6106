"""Study specs: YAML → a typed, validated :class:`StudySpec` (DESIGN.md §4).

A spec is data (``yaml.safe_load``, never ``eval``). Unknown keys, wrong types and
out-of-range values are rejected with the key's path, e.g. ``latent.delta: must be in (0, 1)``,
before anything touches a database.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from autorl.data import resolve_task
from autorl.errors import AutorlError, SpecError
from autorl.study._space import ParamValue, is_searched, values_of

__all__ = [
    "BUDGET_PRESETS",
    "BudgetSpec",
    "CollectSpec",
    "DatasetSpec",
    "DistillSpec",
    "LatentSpec",
    "OptunaComponentSpec",
    "StorageSpec",
    "StudySpec",
    "load_spec",
    "parse_spec",
]

BUDGET_PRESETS: dict[str, dict[str, Any]] = {
    # CI on 2 cores: minutes
    "smoke": {"policy_steps": 600, "eval_every": 200, "eval_seeds": 2, "eval_episodes": 5, "n_trials": 8},
    # a laptop: hours
    "cpu": {"policy_steps": 20_000, "eval_every": 2_000, "eval_seeds": 10, "eval_episodes": 10, "n_trials": 30},
    # the paper's protocol (Appendix A.3), for GPUs
    "paper": {"policy_steps": 500_000, "eval_every": 50_000, "eval_seeds": 10, "eval_episodes": 10, "n_trials": 50},
}
"""Budget defaults per preset; fields given in the spec override them."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CollectSpec(_Spec):
    """How to generate the dataset when ``dataset.path`` does not exist yet."""

    behaviour: Literal["scripted", "ddpg-her"] = "scripted"
    episodes: int = Field(default=300, ge=1)
    seed: int = 0
    workers: int | None = Field(default=None, ge=1)
    timesteps: int | None = Field(default=None, ge=1)
    """ddpg-her only: cap on agent training timesteps."""


class DatasetSpec(_Spec):
    """The full dataset D_full: a path, collected there first if missing."""

    path: str | None = None
    """HDF5 file; default ``studies/data/<study name>.h5``."""
    collect: CollectSpec | None = None
    """How to collect it if the file is missing (omit to require an existing file)."""


class DistillSpec(_Spec):
    """Algorithm 1 settings other than α (which is a latent setting, possibly searched)."""

    k: int = Field(default=2000, ge=1)
    w_tq: float = Field(default=1.0, ge=0)
    w_saco: float = Field(default=1.0, ge=0)
    tau: float = Field(default=0.05, gt=0)
    min_length: int = Field(default=2, ge=1)
    seed: int = 0
    enabled: bool = True
    """False trains the CVAE on D_full (no distillation)."""


def _check_range(value: Any, *, lo: float | None, hi: float | None, lo_open: bool, hi_open: bool, integer: bool) -> Any:
    lb = "(" if lo_open else "["
    rb = ")" if hi_open else "]"
    if lo is not None and hi is not None:
        rule = f"must be in {lb}{lo:g}, {hi:g}{rb}"
    elif lo is not None:
        rule = f"must be {'>' if lo_open else '≥'} {lo:g}"
    else:
        rule = f"must be {'<' if hi_open else '≤'} {hi:g}"
    for v in values_of(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
            raise ValueError(f"{rule} ({'an integer' if integer else 'a number'}), got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise ValueError(f"{rule}, got {v!r}")
        if hi is not None and (v >= hi if hi_open else v > hi):
            raise ValueError(f"{rule}, got {v!r}")
    return value


class LatentSpec(_Spec):
    """The latent stage: δ, W, P, α fixed or searched, plus the CVAE's own settings."""

    delta: ParamValue = 0.06
    window: ParamValue = 10_000
    patience: ParamValue = 2
    alpha: ParamValue = 0.5
    max_steps: int | None = Field(default=None, ge=1)
    fixed_steps: int | None = Field(default=None, ge=1)
    learning_rate: float = Field(default=1e-4, gt=0)
    beta: float = Field(default=0.5, ge=0)
    batch_size: int = Field(default=100, ge=1)
    hidden_units: list[int] = Field(default_factory=lambda: [256, 256], min_length=1)
    activation: str = "relu"
    seed: int = 0

    @field_validator("delta")
    @classmethod
    def _delta(cls, v: Any) -> Any:
        return _check_range(v, lo=0, hi=1, lo_open=True, hi_open=True, integer=False)

    @field_validator("window", "patience")
    @classmethod
    def _positive_int(cls, v: Any) -> Any:
        return _check_range(v, lo=1, hi=None, lo_open=False, hi_open=False, integer=True)

    @field_validator("alpha")
    @classmethod
    def _alpha(cls, v: Any) -> Any:
        return _check_range(v, lo=0, hi=1, lo_open=True, hi_open=False, integer=False)

    @model_validator(mode="after")
    def _modes(self) -> LatentSpec:
        if self.fixed_steps is not None and self.max_steps is not None:
            raise ValueError("give max_steps (adaptive) or fixed_steps (fixed), not both")
        return self


class BudgetSpec(_Spec):
    """How much each trial and the whole study may spend."""

    preset: Literal["smoke", "cpu", "paper"] | None = None
    policy_steps: int | None = Field(default=None, ge=1)
    eval_every: int | None = Field(default=None, ge=1)
    eval_seeds: int | None = Field(default=None, ge=1)
    eval_episodes: int | None = Field(default=None, ge=1)
    n_trials: int | None = Field(default=None, ge=1)
    timeout: float | None = Field(default=None, gt=0)
    """Seconds; the study stops starting trials after this."""

    def resolved(self, name: str) -> Any:
        """A field's value, else the preset's (``smoke`` when no preset is named)."""
        value = getattr(self, name)
        if value is not None:
            return value
        return BUDGET_PRESETS[self.preset or "smoke"].get(name)


class OptunaComponentSpec(_Spec):
    """An Optuna sampler or pruner by class name with keyword arguments."""

    name: str
    kwargs: dict[str, Any] = Field(default_factory=dict)


class StorageSpec(_Spec):
    """Where the study lives and how workers coordinate (DESIGN.md §5)."""

    url: str | None = None
    """SQLAlchemy URL; default ``sqlite:///studies/<study name>.db``."""
    artifacts: str | None = None
    """Artifact store root (a directory); default ``studies/artifacts``."""
    heartbeat_interval: int = Field(default=30, ge=1)
    grace_period: int = Field(default=120, ge=1)
    max_retry: int = Field(default=2, ge=0)
    """Times a failed (e.g. killed) trial is re-queued."""


_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")


class StudySpec(_Spec):
    """One Optuna study over decoupled-PLAS policy/critic and latent settings."""

    name: str
    task: str
    seed: int = 0
    dataset: DatasetSpec = Field(default_factory=DatasetSpec)
    distill: DistillSpec = Field(default_factory=DistillSpec)
    latent: LatentSpec = Field(default_factory=LatentSpec)
    policy: dict[str, ParamValue] = Field(default_factory=dict)
    """PolicyConfig fields: literals or distributions (the policy/critic search space)."""
    budget: BudgetSpec = Field(default_factory=BudgetSpec)
    sampler: OptunaComponentSpec = Field(default_factory=lambda: OptunaComponentSpec(name="TPESampler"))
    pruner: OptunaComponentSpec = Field(default_factory=lambda: OptunaComponentSpec(name="MedianPruner"))
    storage: StorageSpec = Field(default_factory=StorageSpec)
    base_dir: str = "."
    """Directory that relative paths resolve against (default: the current directory)."""

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not _NAME.match(v):
            raise ValueError("must be 1–100 characters of letters, digits, '_', '-', '.'")
        return v

    @field_validator("task")
    @classmethod
    def _task(cls, v: str) -> str:
        try:
            return resolve_task(v).name
        except AutorlError as exc:
            raise ValueError(str(exc)) from None

    @model_validator(mode="after")
    def _policy(self) -> StudySpec:
        from autorl.policy._config import PolicyConfig

        known = {f.name for f in dataclasses.fields(PolicyConfig)}
        for name, value in self.policy.items():
            if name not in known:
                raise ValueError(f"policy.{name}: unknown policy parameter; known: {', '.join(sorted(known))}")
            for candidate in values_of(value):
                try:
                    PolicyConfig(**{name: candidate})
                except SpecError as exc:
                    problem = str(exc).split(": ", 1)[-1]
                    raise ValueError(f"policy.{name}: {problem}") from None
        return self

    @model_validator(mode="after")
    def _components(self) -> StudySpec:
        from autorl.study._optuna import build_pruner, build_sampler

        try:
            build_sampler(self.sampler, seed=self.seed)
            build_pruner(self.pruner)
        except SpecError as exc:
            raise ValueError(str(exc)) from None
        return self

    # -- resolved paths ----------------------------------------------------------------------
    def path(self, p: str) -> Path:
        q = Path(os.path.expanduser(p))
        return q if q.is_absolute() else Path(self.base_dir) / q

    @property
    def dataset_path(self) -> Path:
        return self.path(self.dataset.path or f"studies/data/{self.name}.h5")

    @property
    def storage_url(self) -> str:
        if self.storage.url:
            return self.storage.url
        return f"sqlite:///{self.path(f'studies/{self.name}.db')}"

    @property
    def artifacts_dir(self) -> Path:
        return self.path(self.storage.artifacts or "studies/artifacts")

    @property
    def cache_dir(self) -> Path:
        return self.artifacts_dir / "distill-cache"

    def searched_latent(self) -> list[str]:
        return [n for n in ("delta", "window", "patience", "alpha") if is_searched(getattr(self.latent, n))]

    def with_overrides(self, **changes: Any) -> StudySpec:
        """A copy with top-level fields replaced (re-validated)."""
        data = self.model_dump()
        data.update(changes)
        return parse_spec(data, source="<overrides>")


# pydantic names union members in error locations; they mean nothing to a user
_UNION_TAGS = {
    "float",
    "int",
    "str",
    "bool",
    "none",
    "list[int]",
    "categorical",
    "function-after[_check(), FloatParam]",
    "function-after[_check(), IntParam]",
    "tagged-union[FloatParam,IntParam,CategoricalParam]",
}

_MESSAGES: Mapping[str, Callable[[dict[str, Any]], str]] = {
    "extra_forbidden": lambda ctx: "unknown key (remove it or check its spelling)",
}


def _format(
    exc: ValidationError,
    *,
    hidden: Callable[[str], bool] = _UNION_TAGS.__contains__,
    messages: Mapping[str, Callable[[dict[str, Any]], str]] = _MESSAGES,
) -> str:
    """One line for a pydantic error: ``<key path>: <message>`` per problem, joined by ``; ``.

    Shared by every spec schema of the study stage (study specs, reproduction specs).

    Args:
        exc: the validation error.
        hidden: location parts that are not keys (pydantic's union/validator tags) to leave out.
        messages: error type → message built from the error's ``ctx``; other types keep
            pydantic's message without its ``Value error, `` prefix.
    """
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"] if not (isinstance(x, str) and hidden(x)))
        make = messages.get(err["type"])
        msg = make(err.get("ctx", {})) if make else str(err["msg"]).removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)  # model validators name the key path themselves
    return "; ".join(dict.fromkeys(parts))


def parse_spec(data: Any, *, source: str = "<spec>", base_dir: str | None = None) -> StudySpec:
    """Validate plain data into a :class:`StudySpec`.

    Raises:
        SpecError: one line, ``<source>: <key path>: <problem>``.
    """
    if not isinstance(data, dict):
        raise SpecError(f"{source}: a study spec must be a mapping, got {type(data).__name__}")
    if base_dir is not None:
        data = {**data, "base_dir": base_dir}
    try:
        return StudySpec.model_validate(data)
    except ValidationError as exc:
        raise SpecError(f"{source}: {_format(exc)}") from None


def read_yaml(path: str | os.PathLike[str], *, what: str = "study spec") -> tuple[Path, Any]:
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


def load_spec(path: str | os.PathLike[str]) -> StudySpec:
    """Read a YAML study spec; relative paths in it resolve against the current directory.

    Example:
        >>> spec = load_spec("studies/quickstart.yaml")  # doctest: +SKIP
    """
    p, data = read_yaml(path)
    return parse_spec(data, source=str(p), base_dir=".")
