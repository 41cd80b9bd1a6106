"""Run-layer fixtures: a tiny D_full on disk, a registry in a temp dir, and tiny stage configs."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from autorl.data import make_synthetic_dataset, save_dataset
from autorl.distill import DistillConfig
from autorl.latent import CVAEConfig, CVAERegistry
from autorl.policy import EvaluationConfig, PolicyConfig
from autorl.run import DatasetRef, RunSpec

TASK = "FetchReachDense"


@pytest.fixture
def tiny_h5(tmp_path: Path) -> Path:
    """Six synthetic FetchReachDense episodes saved as D_full."""
    path = tmp_path / "reach.h5"
    save_dataset(make_synthetic_dataset(task=TASK, n_episodes=6, seed=0), path)
    return path


@pytest.fixture
def registry(tmp_path: Path) -> Iterator[CVAERegistry]:
    reg = CVAERegistry(f"sqlite:///{tmp_path}/db.sqlite", tmp_path / "artifacts")
    yield reg
    reg.close()


@pytest.fixture
def tiny_cvae() -> CVAEConfig:
    return CVAEConfig(fixed_steps=20, hidden_units=(16,), batch_size=16)


@pytest.fixture
def tiny_policy() -> PolicyConfig:
    return PolicyConfig(batch_size=16, actor_hidden_size=16, critic_hidden_size=16)


@pytest.fixture
def tiny_eval() -> EvaluationConfig:
    return EvaluationConfig(n_seeds=1, n_episodes=1, vectorization="sync")


@pytest.fixture
def make_spec(
    tiny_h5: Path, tiny_cvae: CVAEConfig, tiny_policy: PolicyConfig, tiny_eval: EvaluationConfig
) -> Callable[..., RunSpec]:
    """``make_spec(**overrides)``: a decoupled 20-step run on ``tiny_h5`` evaluated every 10 steps."""

    def make(**overrides: Any) -> RunSpec:
        fields: dict[str, Any] = {
            "dataset": DatasetRef(path=str(tiny_h5), task=TASK),
            "distill": DistillConfig(alpha=0.5, k=4),
            "cvae": tiny_cvae,
            "policy": tiny_policy,
            "evaluation": tiny_eval,
            "steps": 20,
            "eval_every": 10,
            "seed": 0,
        }
        return RunSpec(**{**fields, **overrides})

    return make
