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


def test_no_reuse_ablation_trains_a_cvae_in_every_trial(spec_data: Any) -> None:
    """``storage.reuse_cvae: false``: trials of one latent key each train their own CVAE, the registry
    stays empty, and the ledger shows no reuse (so no compute saved by it)."""
    from autorl.latent import open_registry

    data = spec_data(latent={"fixed_steps": 20, "hidden_units": [32, 32]})
    data["storage"]["reuse_cvae"] = False
    spec = parse_spec(data)
    study = autorl.optimize(spec, n_trials=2, progress=False)
    assert [t.user_attrs["cvae_reused"] for t in study.trials] == [False, False]
    rows = compute_report(spec.storage_url, spec.name).trials
    assert [(r.cvae_reused, r.cvae_steps) for r in rows] == [(False, 20), (False, 20)]
    with open_registry(spec.storage_url, spec.artifacts_dir) as registry:
        assert registry.list() == []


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


def test_coupled_study_runs_stock_plas_with_its_warmup_before_the_first_report(spec_data: Any) -> None:
    """``coupled:``: every trial is stock PLAS (no D′, no registry), warm-up on top of the policy steps."""
    from autorl.policy import CoupledCVAEConfig

    data = spec_data(coupled={"warmup_fraction": 0.5}, distill=None)
    data["latent"] = {"hidden_units": [32, 32], "learning_rate": 1e-3}
    spec = parse_spec(data)
    objective = Objective(spec)
    trial = optuna.create_study().ask()
    latent, config = objective.suggest(trial)
    run_spec = objective.run_spec(latent, config)
    assert run_spec.mode == "coupled" and run_spec.distill is None
    assert isinstance(run_spec.cvae, CoupledCVAEConfig)
    assert run_spec.cvae.hidden_units == (32, 32) and run_spec.cvae.learning_rate == 1e-3
    assert run_spec.steps == 40 and run_spec.cvae.resolve_warmup(run_spec.steps) == 20  # 20 policy steps after it

    study = autorl.optimize(spec, n_trials=2, progress=False)
    assert [t.state for t in study.trials] == [TrialState.COMPLETE] * 2
    assert all(sorted(t.intermediate_values) == [10, 20] for t in study.trials)  # policy steps, after the warm-up
    rows = compute_report(spec.storage_url, spec.name).trials
    assert {r.cvae_key for r in rows} == {"coupled"}
    assert all(r.cvae_steps == 20 and not r.cvae_reused and r.policy_steps == 20 for r in rows)


def test_coupled_study_searches_the_cvae_learning_rate_and_the_warmup(spec_data: Any) -> None:
    """What a careful user of stock PLAS tunes: the CVAE learning rate and the warm-up fraction (its own
    param); the policy steps after the warm-up stay ``budget.policy_steps``, so trials compare equal progress."""
    from autorl.study.outputs import rebuild_run_spec

    data = spec_data(coupled={"warmup_fraction": {"type": "float", "low": 0.2, "high": 0.6}}, distill=None)
    data["latent"] = {"hidden_units": [32, 32], "learning_rate": {"type": "categorical", "choices": [1e-4, 1e-3]}}
    spec = parse_spec(data)
    objective = Objective(spec)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=3))
    for _ in range(4):
        trial = study.ask()
        latent, config = objective.suggest(trial)
        run_spec = objective.run_spec(latent, config)
        fraction = trial.params["warmup_fraction"]
        assert 0.2 <= fraction <= 0.6 and run_spec.cvae.learning_rate == trial.params["learning_rate"]
        warmup = run_spec.cvae.resolve_warmup(run_spec.steps)
        assert run_spec.steps - warmup == 20 and warmup == round(20 * fraction / (1 - fraction))
        study.tell(trial, 1.0)
        assert rebuild_run_spec(spec, study.trials[-1]) == run_spec  # export and retraining rebuild it
    assert len({t.params["warmup_fraction"] for t in study.trials}) == 4
    data = spec_data(coupled={"warmup_fraction": 0.5}, distill=None)
    data["latent"] = {"hidden_units": [32, 32]}
    fixed = parse_spec(data)
    trial = optuna.create_study().ask()
    Objective(fixed).suggest(trial)
    assert "warmup_fraction" not in trial.params  # a fixed fraction is no param, as before


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"budget": {"batch": 4}}, "budget.batch: a coupled study trains each trial's own CVAE"),
        ({"coupled": {"warmup_fraction": {"type": "float", "low": 0.2, "high": 1.0}}}, "coupled.warmup_fraction"),
        ({"latent": {"delta": {"type": "categorical", "choices": [0.03, 0.1]}}}, "latent.delta: a coupled study"),
        ({"coupled": {"warmup_fraction": 1.0}}, "coupled.warmup_fraction"),
    ],
)
def test_coupled_study_refuses_what_stock_plas_cannot_do(spec_data: Any, change: dict[str, Any], message: str) -> None:
    from autorl.errors import SpecError

    data = spec_data(coupled={"warmup_fraction": 0.5}, distill=None)
    for key, value in change.items():
        data[key] = {**data[key], **value} if isinstance(data.get(key), dict) else value
    with pytest.raises(SpecError, match=message.replace(".", r"\.", 1)):
        parse_spec(data)
