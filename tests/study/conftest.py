"""Tiny study specs on a real (small) scripted FetchReach dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from autorl.data import collect_dataset, save_dataset, scripted_behaviours
from autorl.study import StudySpec, parse_spec


@pytest.fixture(scope="session")
def reach_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "reach.h5"
    ds = collect_dataset(
        task="FetchReachDense",
        behaviours=scripted_behaviours("FetchReachDense"),
        n_episodes=40,
        seed=0,
        behaviour_policy="scripted",
        workers=1,
        progress=False,
    )
    save_dataset(ds, path)
    return path


def tiny_spec_data(root: Path, dataset: Path, **overrides: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "name": "tiny",
        "task": "FetchReachDense",
        "seed": 0,
        "dataset": {"path": str(dataset)},
        "distill": {"k": 20},
        "latent": {
            "delta": {"type": "categorical", "choices": [0.05, 0.5]},
            "window": 10,
            "patience": 1,
            "alpha": 0.5,
            "max_steps": 60,
            "hidden_units": [32, 32],
        },
        "policy": {
            "actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True},
            "batch_size": 32,
            "actor_hidden_size": 32,
            "critic_hidden_size": 32,
        },
        "budget": {"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 3},
        "sampler": {"name": "RandomSampler"},
        "pruner": {"name": "NopPruner"},
        "storage": {
            "url": f"sqlite:///{root / 'study.db'}",
            "artifacts": str(root / "artifacts"),
            "heartbeat_interval": 1,
            "grace_period": 4,
        },
    }
    data.update(overrides)
    return data


@pytest.fixture
def tiny_spec(tmp_path: Path, reach_h5: Path) -> StudySpec:
    return parse_spec(tiny_spec_data(tmp_path, reach_h5))


@pytest.fixture
def spec_data(tmp_path: Path, reach_h5: Path) -> Any:
    """``spec_data(**overrides)`` → tiny spec data rooted in this test's tmp dir."""

    def make(**overrides: Any) -> dict[str, Any]:
        return tiny_spec_data(tmp_path, reach_h5, **overrides)

    return make
