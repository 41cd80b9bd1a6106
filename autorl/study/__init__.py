"""Stage 5: the Optuna study: spec, search space, objective, runner, compute ledger.

* :func:`load_spec` / :func:`parse_spec` — YAML → a validated :class:`StudySpec`.
* :class:`Objective` — one trial: subset → registry → decoupled PLAS → pruned evaluations.
* :func:`optimize` — create or resume the study and run it (the Python API of
  ``autorl optimize``); :func:`join_study` — ``autorl worker``.
* :func:`compute_report` — the ledger's per-trial and total compute (``autorl compute``).
* :func:`reap_orphans` — fail and re-queue trials whose worker died before its first heartbeat
  (database time); :func:`spec_hash` — what a study refuses to be resumed with a different one of.
* What a study leaves behind: kept policies (:func:`keep_policy`, :func:`prune_policies`),
  held-out test scores (:func:`test_trials`, :func:`summarize_tests`), :func:`export_trial`,
  :func:`retrain_trial`, dashboard notes (:func:`annotate_study`, :func:`annotate_registry`).
"""

from __future__ import annotations

from typing import Any

import optuna

from autorl.study._checks import MAX_WORKERS
from autorl.study._export import export_trial, rebuild_run_spec
from autorl.study._heldout import (
    TestResult,
    TestRow,
    TestSummary,
    default_test_seeds,
    summarize_tests,
    test_trials,
    validate_test_seeds,
)
from autorl.study._identity import spec_hash, spec_identity
from autorl.study._keep import (
    KeepPolicies,
    PolicyPruner,
    fresh_trials,
    keep_policy,
    no_complete_reason,
    prune_policies,
    top_trials,
)
from autorl.study._ledger import ComputeReport, Ledger, TrialCompute, compute_report
from autorl.study._notes import annotate_registry, annotate_study
from autorl.study._objective import Objective, SearchSpace
from autorl.study._optuna import build_pruner, build_sampler
from autorl.study._reaper import mark_study
from autorl.study._retrain import RetrainResult, RetrainRun, retrain_trial
from autorl.study._runner import StudySummary, join_study, prepare_dataset, reap_orphans, run_study, summarize_study
from autorl.study._space import CategoricalParam, FloatParam, IntParam, space_section, suggest
from autorl.study._spec import BUDGET_PRESETS, LATENT_PARAMS, StudySpec, load_spec, parse_spec

__all__ = [
    "BUDGET_PRESETS",
    "LATENT_PARAMS",
    "MAX_WORKERS",
    "CategoricalParam",
    "ComputeReport",
    "FloatParam",
    "IntParam",
    "KeepPolicies",
    "Ledger",
    "Objective",
    "PolicyPruner",
    "RetrainResult",
    "RetrainRun",
    "SearchSpace",
    "StudySpec",
    "StudySummary",
    "TestResult",
    "TestRow",
    "TestSummary",
    "TrialCompute",
    "annotate_registry",
    "annotate_study",
    "build_pruner",
    "build_sampler",
    "compute_report",
    "default_test_seeds",
    "export_trial",
    "fresh_trials",
    "join_study",
    "keep_policy",
    "load_spec",
    "mark_study",
    "no_complete_reason",
    "optimize",
    "parse_spec",
    "prepare_dataset",
    "prune_policies",
    "reap_orphans",
    "rebuild_run_spec",
    "retrain_trial",
    "run_study",
    "space_section",
    "spec_hash",
    "spec_identity",
    "suggest",
    "summarize_study",
    "summarize_tests",
    "test_trials",
    "top_trials",
    "validate_test_seeds",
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
