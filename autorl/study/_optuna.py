"""Optuna components by name: samplers and pruners from a spec's ``{name, kwargs}``.

The storage is opened by :func:`autorl._db.open_optuna_storage` (the one factory, with the
settings measured in DESIGN.md §5).
"""

from __future__ import annotations

import warnings
from typing import Any, cast

import optuna

from autorl.errors import SpecError
from autorl.study._spec import OptunaComponentSpec
from autorl.study._workers import worker_seed

__all__ = ["build_pruner", "build_sampler", "uses_wilcoxon"]


def _component(module: Any, kind: str, spec: OptunaComponentSpec, **defaults: Any) -> Any:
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
    spec: OptunaComponentSpec, *, seed: int | None, worker: int | None = None, concurrent: bool = False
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
        spec = OptunaComponentSpec(name=spec.name, kwargs={**spec.kwargs, "constant_liar": True})

    cls = getattr(optuna.samplers, spec.name, None)
    if not (isinstance(cls, type) and "seed" in inspect.signature(cls).parameters):
        return cast("optuna.samplers.BaseSampler", _component(optuna.samplers, "sampler", spec))
    base = spec.kwargs.get("seed", seed)
    if worker is not None and isinstance(base, int) and not isinstance(base, bool):
        base = worker_seed(base, worker)
    seeded = OptunaComponentSpec(name=spec.name, kwargs={**spec.kwargs, "seed": base})
    with warnings.catch_warnings():  # constant_liar is "experimental" in Optuna; batched trials rely on it knowingly
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return cast("optuna.samplers.BaseSampler", _component(optuna.samplers, "sampler", seeded))


def build_pruner(spec: OptunaComponentSpec) -> optuna.pruners.BasePruner:
    """``optuna.pruners.<name>(**kwargs)``; ``PatientPruner``'s ``wrapped_pruner`` is itself a spec."""
    kwargs = dict(spec.kwargs)
    if spec.name == "PatientPruner":
        wrapped = kwargs.pop("wrapped_pruner", None)
        if not isinstance(wrapped, dict):
            raise SpecError("pruner.kwargs.wrapped_pruner: PatientPruner needs {name: ..., kwargs: {...}}")
        try:
            inner = build_pruner(OptunaComponentSpec(**wrapped))
        except (TypeError, ValueError) as exc:
            raise SpecError(f"pruner.kwargs.wrapped_pruner: {exc}") from None
        kwargs["wrapped_pruner"] = inner
    pruner: optuna.pruners.BasePruner = _component(
        optuna.pruners, "pruner", OptunaComponentSpec(name=spec.name, kwargs=kwargs)
    )
    return pruner


def uses_wilcoxon(spec: OptunaComponentSpec) -> bool:
    """WilcoxonPruner compares per-episode rewards, so the objective reports those instead."""
    if spec.name == "WilcoxonPruner":
        return True
    wrapped = spec.kwargs.get("wrapped_pruner")
    return spec.name == "PatientPruner" and isinstance(wrapped, dict) and wrapped.get("name") == "WilcoxonPruner"
