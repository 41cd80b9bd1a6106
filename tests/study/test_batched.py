"""Batched trials (ask-and-tell, continuous batching): the study looks like a single-trial study."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.trial import TrialState

from autorl.study import Objective, compute_report, parse_spec
from autorl.study._batched import optimize_batched


def _study(spec: Any, **kwargs: Any) -> optuna.Study:
    from autorl._db import open_optuna_storage
    from autorl.study import Ledger

    Ledger(spec.storage_url).dispose()
    return optuna.create_study(
        study_name=spec.name,
        storage=open_optuna_storage(spec.storage_url, heartbeat=spec.storage.heartbeat),
        direction="maximize",
        **kwargs,
    )


def test_batch_of_four_with_pruning_refills_slots(spec_data: Any) -> None:
    spec = parse_spec(
        spec_data(
            budget={"policy_steps": 30, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 7},
            pruner={"name": "MedianPruner", "kwargs": {"n_startup_trials": 1, "n_warmup_steps": 0}},
        )
    )
    study = _study(spec, sampler=optuna.samplers.RandomSampler(seed=0), pruner=optuna.pruners.MedianPruner(1, 0))
    objective = Objective(spec, vectorization="sync")
    lines: list[str] = []
    try:
        optimize_batched(study, objective, n_trials=7, batch=4, log=lines.append)
    finally:
        objective.close()
    trials = study.get_trials()
    assert [t.number for t in trials] == list(range(len(trials)))  # contiguous
    states = [t.state for t in trials]
    assert TrialState.RUNNING not in states and TrialState.FAIL not in states
    counted = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) >= 7
    assert any(t.state == TrialState.PRUNED for t in trials)
    # a pruned member's slot was refilled: more than 4 trials ran, and some started after a prune
    assert len(trials) > 4
    rows = compute_report(spec.storage_url, spec.name).trials
    assert sorted(r.trial_number for r in rows) == sorted(t.number for t in counted)  # ledger = Optuna's trials
    for t in counted:
        assert t.user_attrs["cvae_key"] and "cvae_reused" in t.user_attrs
        assert t.intermediate_values  # reported at each evaluation
    for t in trials:
        if t.state == TrialState.COMPLETE:
            assert max(t.intermediate_values) == 30 and t.user_attrs["policy_steps"] == 30


def test_batched_member_equals_the_single_trial_path(spec_data: Any, tmp_path: Path) -> None:
    """Same params, same seed: a trial trained in a batch of 2 gets the value the single-trial loop gets."""
    data = spec_data(budget={"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 2})
    spec = parse_spec(data)
    params = [{"delta": 0.05, "actor_learning_rate": 1e-4}, {"delta": 0.05, "actor_learning_rate": 5e-4}]

    single = _study(spec)
    for p in params:
        single.enqueue_trial(p)
    objective = Objective(spec, vectorization="sync")
    try:
        single.optimize(objective, n_trials=2)
    finally:
        objective.close()

    spec2 = parse_spec({**data, "name": "tiny-batched"})
    batched = _study(spec2)
    for p in params:
        batched.enqueue_trial(p)
    objective = Objective(spec2, vectorization="sync")
    try:
        optimize_batched(batched, objective, n_trials=2, batch=2)
    finally:
        objective.close()
    a = {t.params["actor_learning_rate"]: t for t in single.get_trials()}
    b = {t.params["actor_learning_rate"]: t for t in batched.get_trials()}
    for lr in a:
        assert b[lr].value == pytest.approx(a[lr].value, rel=1e-4, abs=1e-4)
        assert b[lr].intermediate_values.keys() == a[lr].intermediate_values.keys()
