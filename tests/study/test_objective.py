"""The objective (autorl.study._objective) on a tiny real study: custom search space, Python API, pruning."""

from __future__ import annotations

from typing import Any

import optuna
import pytest
from optuna.trial import TrialState

import autorl
from autorl.study import Objective, StudySpec, compute_report, parse_spec


def test_python_api_custom_search_space(spec_data: Any) -> None:
    spec = parse_spec(spec_data(latent={"window": 10, "patience": 1, "max_steps": 30, "hidden_units": [32, 32]}))

    def space(trial: optuna.Trial) -> dict[str, object]:
        return {
            "critic_learning_rate": trial.suggest_float("critic_learning_rate", 1e-4, 1e-3, log=True),
            "batch_size": 32,
            "actor_hidden_size": 32,
            "critic_hidden_size": 32,
        }

    study = autorl.optimize(spec, search_space=space, n_trials=2, progress=False)
    assert all(set(t.params) == {"critic_learning_rate"} for t in study.trials)
    # the objective as a class, driven by a user's own Optuna study
    own = optuna.create_study(direction="maximize", storage=spec.storage_url, study_name="own")
    own.optimize(autorl.Objective(spec, search_space=space), n_trials=1)
    assert own.trials[0].state == TrialState.COMPLETE
    assert own.trials[0].user_attrs["cvae_reused"] is True  # same latent key as the first study


def test_non_finite_loss_prunes(tiny_spec: StudySpec, monkeypatch: pytest.MonkeyPatch) -> None:
    from autorl.errors import NonFiniteLossError
    from autorl.run import _run

    def boom(*_a: object, **_k: object) -> object:
        raise NonFiniteLossError("critic loss is nan at step 3")

    monkeypatch.setattr(_run, "train_policy", boom)
    study = optuna.create_study(direction="maximize", storage=tiny_spec.storage_url, study_name="nan")
    study.optimize(Objective(tiny_spec), n_trials=1)
    t = study.trials[0]
    assert t.state == TrialState.PRUNED
    assert "non-finite" in t.user_attrs["pruned_reason"]
    rows = compute_report(tiny_spec.storage_url, "nan").trials
    assert [(r.trial_number, r.state, r.policy_steps) for r in rows] == [(0, "pruned", 0)]  # the CVAE is accounted
