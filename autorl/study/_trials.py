"""What one trial of a study runs, from the spec alone: its suggestions and its :class:`~autorl.run.RunSpec`.

The spec layer's bridge to the run layer. The objective (:class:`~autorl.study.Objective`), the
held-out tests, export and retraining all call these functions, so none of them builds an
objective to learn what a trial ran.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import optuna

from autorl.latent import CVAEConfig
from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig
from autorl.run import RunSpec
from autorl.study._space import is_searched, suggest
from autorl.study._spec import COUPLED_LATENT_FIELDS, StudySpec

WARMUP_PARAM = "warmup_fraction"
"""The param a coupled study that searches ``coupled.warmup_fraction`` records it under."""

__all__ = ["SearchSpace", "aggregate", "build_run_spec", "member_seeds", "suggest_trial", "tuning_evaluation"]

SearchSpace = Callable[[optuna.Trial], dict[str, Any]]
"""A user's policy/critic space: returns ``PolicyConfig`` keyword arguments for a trial."""


def member_seeds(spec: StudySpec, trial_number: int) -> tuple[int, ...]:
    """The training seeds of a trial's ``budget.seeds_per_trial`` members.

    Member 0 trains with the study's ``seed``, as every trial of a study with one seed per trial
    does (so S = 1 reproduces earlier studies); member j ≥ 1 with a seed drawn by numpy's
    ``SeedSequence`` from (study seed, trial number, j): distinct across members and trials, and
    the same on every machine and worker.

    Example:
        >>> from autorl.study import StudySpec
        >>> spec = StudySpec(name="s", task="FetchReachDense", seed=0, budget={"batch": 3, "seeds_per_trial": 3})
        >>> member_seeds(spec, 7)[0], len(set(member_seeds(spec, 7)))
        (0, 3)
    """
    import numpy as np

    seeds = [spec.seed]
    for j in range(1, spec.budget.seeds_per_trial):
        state = np.random.SeedSequence([spec.seed, trial_number, j]).generate_state(1, dtype=np.uint32)
        seeds.append(int(state[0]) & 0x7FFFFFFF)
    return tuple(seeds)


def aggregate(values: Any, how: Literal["mean", "median", "iqm"] = "mean", axis: int = 0) -> Any:
    """Members' values aggregated along ``axis`` (``budget.seed_aggregate``): mean, median, or
    interquartile mean (the mean of the middle 50%, ``scipy.stats.trim_mean(…, 0.25)``; with fewer than
    4 values it trims nothing, so it is their mean). Returns a float for 1-d input, else an array."""
    import numpy as np

    a = np.asarray(values, dtype=np.float64)
    if how == "mean":
        out = a.mean(axis=axis)
    elif how == "median":
        out = np.median(a, axis=axis)
    elif how == "iqm":
        from scipy.stats import trim_mean

        out = trim_mean(a, 0.25, axis=axis)
    else:  # pragma: no cover - the spec validates it
        raise ValueError(f"unknown aggregate {how!r}")
    return float(out) if np.ndim(out) == 0 else out


def tuning_evaluation(spec: StudySpec, *, vectorization: Literal["auto", "sync", "async"] = "auto") -> EvaluationConfig:
    """The evaluation a study's trials are scored with: ``budget.eval_seeds`` × ``eval_episodes`` from ``seed``."""
    b = spec.budget
    return EvaluationConfig(
        n_seeds=int(b.resolved("eval_seeds")),
        n_episodes=int(b.resolved("eval_episodes")),
        seed=spec.seed,
        vectorization=vectorization,
    )


def suggest_trial(
    spec: StudySpec, trial: optuna.Trial, *, search_space: SearchSpace | None = None
) -> tuple[dict[str, Any], PolicyConfig]:
    """A trial's latent settings (δ, W, P, α and any other ``latent`` key, in :meth:`StudySpec.latent_order`)
    and its policy config (the spec's policy space, or ``search_space(trial)``).

    Replayed on a ``FrozenTrial`` (export, retraining) it answers each ``suggest_*`` with the
    recorded value."""
    latent = {n: suggest(trial, n, spec.latent[n]) for n in spec.latent_order()}
    if spec.coupled is not None and is_searched(spec.coupled.warmup_fraction):
        latent[WARMUP_PARAM] = suggest(trial, WARMUP_PARAM, spec.coupled.warmup_fraction)
    if search_space is not None:
        params = dict(search_space(trial))
    else:
        params = {n: suggest(trial, n, v) for n, v in spec.policy.items()}
    return latent, PolicyConfig(**params)


def build_run_spec(
    spec: StudySpec,
    latent: dict[str, Any],
    policy: PolicyConfig,
    *,
    vectorization: Literal["auto", "sync", "async"] = "auto",
) -> RunSpec:
    """The run of one trial: the spec's data, D′ with the trial's α, its CVAE and policy.

    A coupled study's run is stock PLAS: no D′, the CVAE trained in a warm-up of
    ``warmup_fraction`` of the total steps (the trial's ``warmup_fraction`` param where the spec
    searches it), then ``policy_steps`` policy steps.
    """
    budget = spec.budget
    evaluation = tuning_evaluation(spec, vectorization=vectorization)
    policy_steps = int(budget.resolved("policy_steps"))
    if spec.coupled is not None:  # stock PLAS: the warm-up comes on top of the policy steps
        network: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in latent.items() if k in COUPLED_LATENT_FIELDS
        }
        fraction = float(latent.get(WARMUP_PARAM, spec.coupled.warmup_fraction))  # type: ignore[arg-type]
        warmup = round(policy_steps * fraction / (1.0 - fraction))
        return RunSpec(
            dataset=spec.dataset_ref,
            distill=None,
            cvae=CoupledCVAEConfig(**network, warmup_fraction=fraction, warmup_steps=warmup),
            policy=policy,
            evaluation=evaluation,
            steps=warmup + policy_steps,
            eval_every=int(budget.resolved("eval_every")),
            seed=spec.seed,
        )
    cvae_fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in latent.items() if k != "alpha"}
    distill = spec.distill
    if distill is not None and "alpha" in latent:
        distill = dataclasses.replace(distill, alpha=float(latent["alpha"]))
    return RunSpec(
        dataset=spec.dataset_ref,
        distill=distill,
        cvae=CVAEConfig(**cvae_fields),
        policy=policy,
        evaluation=evaluation,
        steps=policy_steps,
        eval_every=int(budget.resolved("eval_every")),
        seed=spec.seed,
        reuse_cvae=spec.storage.reuse_cvae,
    )
