"""Optuna components by name: samplers and pruners from a ``{name, kwargs}``.

The bottom of ``study/``'s spec layer: it takes any object with ``name`` and ``kwargs`` (a spec's
``sampler``/``pruner`` section, or a :class:`Component`) and imports nothing of the study but the
workers' seed rule, so the spec (:mod:`autorl.study._spec`) validates its sampler and pruner with it. The storage is opened by
:func:`autorl._optuna_compat.open_optuna_storage` (the one factory, with the settings measured in DESIGN.md §5).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import optuna

from autorl.errors import SpecError
from autorl.study._workers import worker_seed

__all__ = ["Component", "ComponentLike", "build_pruner", "build_sampler", "uses_wilcoxon"]


class ComponentLike(Protocol):
    """An Optuna class name and its keyword arguments (a spec's ``sampler`` or ``pruner``)."""

    @property
    def name(self) -> str: ...

    @property
    def kwargs(self) -> Mapping[str, Any]: ...


@dataclass(frozen=True)
class Component:
    """A :class:`ComponentLike` built here (a seeded sampler, a wrapped pruner)."""

    name: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)


def _component(module: Any, kind: str, spec: ComponentLike, **defaults: Any) -> Any:
    cls = getattr(module, spec.name, None)
    base = optuna.samplers.BaseSampler if kind == "sampler" else optuna.pruners.BasePruner
    if not (isinstance(cls, type) and issubclass(cls, base)):
        names = sorted(n for n in dir(module) if n.endswith(kind.capitalize()) and not n.startswith("Base"))
        raise SpecError(f"{kind}.name: unknown Optuna {kind} {spec.name!r}; choose one of {', '.join(names)}")
    kwargs = {**defaults, **spec.kwargs}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{kind}.kwargs: {spec.name}({', '.join(kwargs)}) is invalid: {exc}") from None


def build_sampler(
    spec: ComponentLike, *, seed: int | None, worker: int | None = None, concurrent: bool = False
) -> optuna.samplers.BaseSampler:
    """``optuna.samplers.<name>(**kwargs)``, seeded when the sampler takes a seed.

    The base seed is the spec's ``kwargs.seed`` when given, else ``seed``. With ``worker`` (a
    number unique within the study, :func:`~autorl.study._workers.register_worker`) the sampler
    gets :func:`~autorl.study._workers.worker_seed` of (base, worker) instead, so that parallel
    workers never draw the same sequence; without it (validation) the base seed itself.
    ``concurrent`` (batched trials: K asks before any tell) builds TPE with
    ``constant_liar=True`` unless the spec sets it.
    """
    import inspect

    if concurrent and spec.name == "TPESampler" and "constant_liar" not in spec.kwargs:
        spec = Component(spec.name, {**spec.kwargs, "constant_liar": True})

    cls = getattr(optuna.samplers, spec.name, None)
    if not (isinstance(cls, type) and "seed" in inspect.signature(cls).parameters):
        return cast("optuna.samplers.BaseSampler", _component(optuna.samplers, "sampler", spec))
    base = spec.kwargs.get("seed", seed)
    if worker is not None and isinstance(base, int) and not isinstance(base, bool):
        base = worker_seed(base, worker)
    seeded = Component(spec.name, {**spec.kwargs, "seed": base})
    with warnings.catch_warnings():  # constant_liar is "experimental" in Optuna; batched trials rely on it knowingly
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return cast("optuna.samplers.BaseSampler", _component(optuna.samplers, "sampler", seeded))


def build_pruner(spec: ComponentLike) -> optuna.pruners.BasePruner:
    """``optuna.pruners.<name>(**kwargs)``; ``PatientPruner``'s ``wrapped_pruner`` is itself a ``{name, kwargs}``."""
    kwargs = dict(spec.kwargs)
    if spec.name == "PatientPruner":
        wrapped = kwargs.pop("wrapped_pruner", None)
        needs = "PatientPruner needs {name: ..., kwargs: {...}}"
        if not isinstance(wrapped, dict):
            raise SpecError(f"pruner.kwargs.wrapped_pruner: {needs}")
        extra = sorted(set(wrapped) - {"name", "kwargs"})
        if extra or not isinstance(wrapped.get("name"), str) or not isinstance(wrapped.get("kwargs", {}), dict):
            why = f"unknown key {extra[0]!r}" if extra else needs
            raise SpecError(f"pruner.kwargs.wrapped_pruner: {why}")
        kwargs["wrapped_pruner"] = build_pruner(Component(wrapped["name"], wrapped.get("kwargs", {})))
    pruner: optuna.pruners.BasePruner = _component(optuna.pruners, "pruner", Component(spec.name, kwargs))
    return pruner


def uses_wilcoxon(spec: ComponentLike) -> bool:
    """WilcoxonPruner compares per-episode rewards, so the objective reports those instead."""
    if spec.name == "WilcoxonPruner":
        return True
    wrapped = spec.kwargs.get("wrapped_pruner")
    return spec.name == "PatientPruner" and isinstance(wrapped, dict) and wrapped.get("name") == "WilcoxonPruner"
