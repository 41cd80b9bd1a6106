"""Issue 15 end to end at smoke size: a Minari-sourced study, a Hopper study, and an FQE study
with ``evaluation: none`` that prunes. Each is a real ``run_study`` on a real env."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import optuna
import pytest
from optuna.trial import TrialState
from typer.testing import CliRunner

from autorl.cli import app
from autorl.data import load_dataset
from autorl.study import compute_report, parse_spec, run_study

pytestmark = pytest.mark.slow

TINY_NETS = {"hidden_units": [32, 32]}
TINY_POLICY = {"batch_size": 32, "actor_hidden_size": 32, "critic_hidden_size": 32}


def _spec(root: Path, **overrides: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "name": "byo",
        "seed": 0,
        "distill": {"k": 20},
        "latent": {"delta": 0.5, "window": 10, "patience": 1, "alpha": 0.5, "max_steps": 60, **TINY_NETS},
        "policy": {"actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True}, **TINY_POLICY},
        "budget": {"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 3},
        "sampler": {"name": "RandomSampler", "kwargs": {"seed": 0}},
        "pruner": {"name": "NopPruner"},
        "evaluation": {"test_top_k": 1, "test_episodes": 1, "test_seeds": [100]},
        "storage": {"url": f"sqlite:///{root / 'study.db'}", "artifacts": str(root / "artifacts")},
    }
    data.update(overrides)
    return data


def test_a_minari_sourced_study_runs_end_to_end(tmp_path: Path) -> None:
    import warnings

    import minari

    collector = minari.DataCollector(gym.make("InvertedPendulum-v5"))
    rng = np.random.default_rng(0)
    for e in range(30):
        collector.reset(seed=e)
        done = False
        while not done:
            _o, _r, terminated, truncated, _ = collector.step(rng.uniform(-3, 3, size=1).astype(np.float32))
            done = terminated or truncated
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        collector.create_dataset(dataset_id="test/pendulum/random-v0", algorithm_name="uniform-random")
    spec = parse_spec(
        _spec(
            tmp_path,
            task="InvertedPendulum-v5",
            dataset={"path": str(tmp_path / "data" / "pendulum.h5"), "minari": "test/pendulum/random-v0"},
        )
    )
    study = run_study(spec, progress=False)
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(complete) == 3
    ds = load_dataset(tmp_path / "data" / "pendulum.h5")  # converted once, cached where the spec says
    assert ds.metadata.extra["source"] == {"minari": "test/pendulum/random-v0"} and ds.n_episodes == 30
    assert ds.metadata.extra["success_term"] is False
    best = study.best_trial
    assert best.value is not None and best.value >= 1.0  # InvertedPendulum pays 1 per step it stays up
    assert isinstance(best.user_attrs.get("test_reward_mean"), float)  # tested on its held-out seed


def test_a_hopper_study_with_sac_data_runs_end_to_end(tmp_path: Path) -> None:
    spec = parse_spec(
        _spec(
            tmp_path,
            task="Hopper-v5",
            dataset={
                "path": str(tmp_path / "data" / "hopper.h5"),
                "collect": {"behaviour": "sac", "episodes": 10, "timesteps": 600, "workers": 1},
            },
        )
    )
    study = run_study(spec, progress=False)
    assert len(study.get_trials(states=(TrialState.COMPLETE,))) == 3
    ds = load_dataset(tmp_path / "data" / "hopper.h5")
    assert ds.metadata.behaviour_policy == "sac" and ds.metadata.behaviours == ("expert", "medium")
    assert ds.terminals.sum() > 0  # an untrained hopper falls: terminated, as the env says
    assert study.user_attrs["data"]["success_term"] is False  # no goal: Algorithm 1's success term is off
    best = study.best_trial.user_attrs
    assert isinstance(best["test_reward_mean"], float) and best["test_success_rate"] is None  # nothing to succeed at
    assert "success_rate" not in best
    totals = compute_report(spec.storage_url, "byo").totals
    assert totals["cvae_trainings"] == 1 and totals["cvae_reuses"] == 2


def test_an_fqe_study_without_a_simulator_prunes(tmp_path: Path, reach_h5: Path) -> None:
    """``evaluation: none``: FQE on held-out episodes is the only signal, it is reported and prunes."""
    spec_path = tmp_path / "fqe.yaml"
    data = _spec(
        tmp_path,
        name="fqe",
        task="FetchReachDense",
        dataset={"path": str(reach_h5)},
        objective={"kind": "fqe", "holdout": 0.25, "fqe": {"steps": 50, "n_critics": 2}},
        evaluation="none",
        budget={"policy_steps": 40, "eval_every": 10, "n_trials": 8, "batch": 2},
        sampler={"name": "RandomSampler", "kwargs": {"seed": 1}},
        pruner={"name": "MedianPruner", "kwargs": {"n_startup_trials": 1, "n_warmup_steps": 0}},
    )
    import yaml

    spec_path.write_text(yaml.safe_dump(data))
    res = CliRunner().invoke(app, ["optimize", str(spec_path), "--json"])
    assert res.exit_code == 0, res.output[-3000:]
    summary = json.loads(res.stdout[res.stdout.index("{") :])
    study = optuna.load_study(study_name="fqe", storage=f"sqlite:///{tmp_path / 'study.db'}")
    pruned = study.get_trials(states=(TrialState.PRUNED,))
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert pruned, "the FQE signal prunes"
    assert summary["n_failed"] == 0 and len(pruned) + len(complete) == 8
    for t in complete:
        assert t.value == pytest.approx(t.user_attrs["fqe_value"])
        assert "env_reward" not in t.user_attrs and "test_reward_mean" not in t.user_attrs  # no simulator
        assert t.user_attrs["ope_seconds"] > 0
        assert len(t.intermediate_values) == 4  # one FQE estimate per evaluation
    assert summary["data"] == {
        "task": "FetchReachDense",
        "success_term": True,
        "source": "scripted",
        "objective": "fqe",
        "simulator": False,
    }
    totals = compute_report(f"sqlite:///{tmp_path / 'study.db'}", "fqe").totals
    assert totals["ope_seconds"] > 0 and totals["ope_seconds"] <= totals["eval_seconds"]
