"""The objective and runner on a tiny real study: user attrs, ledger, resume, Python API."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.trial import TrialState
from typer.testing import CliRunner

import autorl
from autorl.cli import app
from autorl.study import Objective, StudySpec, compute_report, parse_spec, run_study


def test_study_runs_records_and_resumes(tiny_spec: StudySpec) -> None:
    study = run_study(tiny_spec, progress=False)
    trials = study.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED))
    assert len(trials) == 3
    assert [t.number for t in study.trials] == list(range(len(study.trials)))
    for t in trials:
        assert len(t.user_attrs["cvae_key"]) == 64
        assert t.user_attrs["subset_key"]
        assert isinstance(t.user_attrs["cvae_reused"], bool)
        assert set(t.params) == {"delta", "actor_learning_rate"}
    report = compute_report(tiny_spec.storage_url, "tiny")
    assert [r.trial_number for r in report.trials] == [t.number for t in trials]
    keys = {t.user_attrs["cvae_key"] for t in trials}
    totals = report.totals
    # every distinct latent key trained exactly once, every other use a reuse
    assert totals["cvae_trainings"] == len(keys)
    assert totals["cvae_reuses"] == 3 - len(keys)
    assert study.user_attrs["compute"]["cvae_trainings"] == len(keys)
    for r in report.trials:
        t = study.trials[r.trial_number]
        assert r.cvae_key == t.user_attrs["cvae_key"]
        assert r.cvae_reused == t.user_attrs["cvae_reused"]
        assert (r.cvae_seconds_saved > 0) == r.cvae_reused
    # resuming with the same budget runs nothing; a larger budget runs only the remainder
    again = run_study(tiny_spec, progress=False)
    assert len(again.trials) == 3
    more = run_study(tiny_spec, n_trials=4, progress=False)
    assert len(more.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED))) == 4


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


def test_cli_compute_json(tiny_spec: StudySpec, tmp_path: Path) -> None:
    run_study(tiny_spec, n_trials=2, progress=False)
    res = CliRunner().invoke(app, ["compute", "tiny", "--storage", tiny_spec.storage_url, "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    for key in (
        "cvae_trainings",
        "cvae_reuses",
        "cvae_seconds_trained",
        "cvae_seconds_saved",
        "coupled_equivalent_seconds",
        "actual_seconds",
        "trials",
    ):
        assert key in data
    assert len(data["trials"]) == 2
    assert all("cvae_key" in t for t in data["trials"])
    out = tmp_path / "report.html"
    res = CliRunner().invoke(
        app,
        [
            "report",
            "tiny",
            "--out",
            str(out),
            "--storage",
            tiny_spec.storage_url,
            "--artifacts",
            str(tiny_spec.artifacts_dir),
        ],
    )
    assert res.exit_code == 0, res.output
    html = out.read_text()
    assert "Optimisation history" in html and "Compute saved" in html and "CVAE loss curves" in html


def test_cli_compute_unknown_study(tiny_spec: StudySpec) -> None:
    res = CliRunner().invoke(app, ["compute", "nope", "--storage", tiny_spec.storage_url])
    assert res.exit_code == 2
    assert "no ledger rows" in res.stderr


def test_reap_orphans_fails_and_requeues_a_trial_without_heartbeat(tiny_spec: StudySpec) -> None:
    import time

    from autorl._db import open_optuna_storage
    from autorl._optuna_compat import study_id
    from autorl.study import reap_orphans

    storage = open_optuna_storage(tiny_spec.storage_url, heartbeat=tiny_spec.storage.heartbeat)
    study = optuna.create_study(study_name="orphan", storage=storage, direction="maximize")
    # a worker that died between creating its trial and its first heartbeat leaves this behind
    trial_id = storage.create_new_trial(study_id(study))
    storage.set_trial_param(trial_id, "x", 0.5, optuna.distributions.FloatDistribution(0.0, 1.0))
    assert reap_orphans(study, grace_period=60.0) == []  # too young to call dead
    time.sleep(1.2)
    assert reap_orphans(study, grace_period=1.0) == [0]
    trials = study.get_trials()
    assert trials[0].state == TrialState.FAIL
    assert trials[1].state == TrialState.WAITING
    assert trials[1].system_attrs["fixed_params"] == {"x": 0.5}  # the retry re-uses its parameters
    assert trials[1].user_attrs["retried_from"] == 0
