"""Stage 5: the Optuna study: spec, search space, objective, runner, compute ledger.

* :func:`load_spec` / :func:`parse_spec` — YAML → a validated :class:`StudySpec`.
* :class:`Objective` — one trial: subset → registry → decoupled PLAS → pruned evaluations.
* :func:`optimize` — create or resume the study and run it (the Python API of
  ``autorl optimize``); :func:`join_study` — ``autorl worker``.
* :func:`compute_report` — the ledger's per-trial and total compute (``autorl compute``).
* :func:`reap_orphans` — fail and re-queue trials whose worker died before its first heartbeat
  (database time); :func:`spec_hash` — what a study refuses to be resumed with a different one of.
* What a study leaves behind (:mod:`autorl.study.outputs`): kept policies (:func:`load_kept_policy`,
  :func:`evaluate_kept_policy`), held-out test scores (:func:`test_trials`, :func:`summarize_tests`),
  :func:`export_trial`, :func:`retrain_trial`, the dashboard note (:func:`annotate_study`).
* :func:`open_study` — a study and the spec it stored (``autorl test``, ``export``, ``retrain``).
"""

from __future__ import annotations

from typing import Any

import optuna

from autorl.study._identity import open_study, spec_hash
from autorl.study._ledger import ComputeReport, Ledger, TrialCompute, compute_report
from autorl.study._objective import Objective, SearchSpace
from autorl.study._runner import StudySummary, join_study, prepare_dataset, reap_orphans, run_study, summarize_study
from autorl.study._space import suggest
from autorl.study._spec import COUPLED_LATENT_FIELDS, StudySpec, load_spec, parse_spec
from autorl.study._trials import aggregate, member_seeds
from autorl.study.outputs import (
    KeepPolicies,
    RetrainResult,
    RetrainRun,
    TestResult,
    TestRow,
    TestSummary,
    annotate_study,
    evaluate_kept_policy,
    export_trial,
    fresh_trials,
    load_kept_policy,
    no_complete_reason,
    rebuild_run_spec,
    retrain_trial,
    summarize_tests,
    test_trials,
)

__all__ = [
    "COUPLED_LATENT_FIELDS",
    "ComputeReport",
    "KeepPolicies",
    "Ledger",
    "Objective",
    "RetrainResult",
    "RetrainRun",
    "SearchSpace",
    "StudySpec",
    "StudySummary",
    "TestResult",
    "TestRow",
    "TestSummary",
    "TrialCompute",
    "aggregate",
    "annotate_study",
    "compute_report",
    "evaluate_kept_policy",
    "export_trial",
    "fresh_trials",
    "join_study",
    "load_kept_policy",
    "load_spec",
    "member_seeds",
    "no_complete_reason",
    "open_study",
    "optimize",
    "parse_spec",
    "prepare_dataset",
    "reap_orphans",
    "rebuild_run_spec",
    "retrain_trial",
    "run_study",
    "spec_hash",
    "suggest",
    "summarize_study",
    "summarize_tests",
    "test_trials",
]


def optimize(
    spec: StudySpec | str,
    *,
    search_space: SearchSpace | None = None,
    n_trials: int | None = None,
    storage: str | None = None,
    study_name: str | None = None,
    workers: int = 1,
    **kwargs: Any,
) -> optuna.Study:
    """Run (or resume) a study and return it.

    Args:
        spec: a :class:`StudySpec` or the path of a YAML spec.
        search_space: ``search_space(trial) -> dict`` of ``PolicyConfig`` fields, replacing
            the spec's policy space.
        n_trials: total COMPLETE+PRUNED trials wanted (default: the spec's budget).
        storage: SQLAlchemy URL overriding the spec's.
        study_name: overrides the spec's name.
        workers: local worker processes.
        **kwargs: forwarded to :func:`run_study` (``log``, ``progress``, ``allow_spec_change``).

    Example:
        >>> import autorl
        >>> def space(trial):
        ...     return {"actor_learning_rate": trial.suggest_float("actor_learning_rate", 1e-5, 1e-3, log=True)}
        >>> study = autorl.optimize("studies/quickstart.yaml", search_space=space, n_trials=2)  # doctest: +SKIP
    """
    if isinstance(spec, str):
        spec = load_spec(spec)
    return run_study(
        spec,
        search_space=search_space,
        n_trials=n_trials,
        storage=storage,
        study_name=study_name,
        workers=workers,
        **kwargs,
    )


_DEPRECATED: dict[str, str] = {
    "BUDGET_PRESETS": "autorl.study._spec",
    "LATENT_PARAMS": "autorl.study._spec",
    "MAX_WORKERS": "autorl.study._checks",
    "CategoricalParam": "autorl.study._space",
    "FloatParam": "autorl.study._space",
    "IntParam": "autorl.study._space",
    "space_section": "autorl.study._space",
    "build_pruner": "autorl.study._optuna",
    "build_sampler": "autorl.study._optuna",
    "mark_study": "autorl.study._reaper",
    "spec_identity": "autorl.study._identity",
    "annotate_registry": "autorl.study.outputs",
    "default_test_seeds": "autorl.study.outputs",
    "validate_test_seeds": "autorl.study._spec",
    "PolicyPruner": "autorl.study.outputs",
    "keep_policy": "autorl.study.outputs",
    "prune_policies": "autorl.study.outputs",
    "top_trials": "autorl.study.outputs",
}
"""Names this package exported before 0.2 that nothing outside it used; each still works, with a
``DeprecationWarning`` naming where it lives, for one release."""


def __getattr__(name: str) -> Any:
    module = _DEPRECATED.get(name)
    if module is None:
        raise AttributeError(f"module 'autorl.study' has no attribute {name!r}")
    import importlib
    import warnings

    warnings.warn(
        f"autorl.study.{name} is deprecated and leaves the public API in the next release; "
        f"it is internal ({module}.{name})",
        DeprecationWarning,
        stacklevel=2,
    )
    return getattr(importlib.import_module(module), name)
