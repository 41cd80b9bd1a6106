"""``RunSpec``, ``DatasetRef``, ``CollectConfig``: every field validated, one message format, JSON-able."""

from __future__ import annotations

import json
import math
import pickle
from typing import Any

import pytest

from autorl.distill import DistillConfig
from autorl.errors import ConfigError
from autorl.latent import CVAEConfig
from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig
from autorl.run import CollectConfig, DatasetRef, RunSpec

REF = DatasetRef(path="reach.h5", task="FetchReachDense")


def _spec(**overrides: Any) -> RunSpec:
    fields: dict[str, Any] = {
        "dataset": REF,
        "distill": DistillConfig(alpha=0.5, k=4),
        "cvae": CVAEConfig(fixed_steps=20),
        "steps": 20,
    }
    return RunSpec(**{**fields, **overrides})


# -- CollectConfig --------------------------------------------------------------------------
def test_collect_config_defaults_and_to_dict() -> None:
    c = CollectConfig()
    assert (c.behaviour, c.episodes, c.seed, c.workers, c.timesteps) == ("scripted", 300, 0, None, None)
    d = CollectConfig(behaviour="ddpg-her", episodes=4, seed=3, workers=2, timesteps=1000).to_dict()
    assert d == {"behaviour": "ddpg-her", "episodes": 4, "seed": 3, "workers": 2, "timesteps": 1000}
    assert CollectConfig(**d) == CollectConfig(behaviour="ddpg-her", episodes=4, seed=3, workers=2, timesteps=1000)
    json.dumps(d)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("behaviour", "human", "CollectConfig.behaviour: must be one of scripted, ddpg-her, sac, got 'human'"),
        ("behaviour", True, "CollectConfig.behaviour: must be one of scripted, ddpg-her, sac, got True"),
        ("episodes", 0, "CollectConfig.episodes: must be an integer ≥ 1, got 0"),
        ("episodes", 2.0, "CollectConfig.episodes: must be an integer ≥ 1, got 2.0"),
        ("episodes", "4", "CollectConfig.episodes: must be an integer ≥ 1, got '4'"),
        ("seed", -1, "CollectConfig.seed: must be an integer ≥ 0, got -1"),
        ("seed", True, "CollectConfig.seed: must be an integer ≥ 0, got True"),
        ("workers", 0, "CollectConfig.workers: must be an integer ≥ 1 or None, got 0"),
        ("timesteps", 0, "CollectConfig.timesteps: must be an integer ≥ 1 or None, got 0"),
        ("timesteps", 1.5, "CollectConfig.timesteps: must be an integer ≥ 1 or None, got 1.5"),
    ],
)
def test_collect_config_rejects(field: str, value: Any, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        CollectConfig(**{field: value})
    assert str(info.value) == message
    assert (info.value.owner, info.value.field) == ("CollectConfig", field)


def test_collect_config_ddpg_her_settings_validate_into_the_config_and_cap_with_timesteps() -> None:
    from autorl.data import DDPGHERConfig

    c = CollectConfig(behaviour="ddpg-her", timesteps=5000, ddpg_her={"train_reward": "sparse", "gamma": 0.95})  # type: ignore[arg-type]
    assert c.ddpg_her == DDPGHERConfig(train_reward="sparse", gamma=0.95)
    assert c.ddpg_her_config == DDPGHERConfig(train_reward="sparse", gamma=0.95, total_timesteps=5000)
    assert CollectConfig(behaviour="ddpg-her").ddpg_her_config == DDPGHERConfig()  # the paper's settings
    d = json.loads(json.dumps(c.to_dict()))
    assert CollectConfig(**d) == c and hash(c) == hash(CollectConfig(**d))
    assert "ddpg_her" not in CollectConfig(behaviour="ddpg-her").to_dict()  # records made before the field
    with pytest.raises(ConfigError) as info:
        CollectConfig(behaviour="ddpg-her", ddpg_her={"gamma": 2.0})  # type: ignore[arg-type]
    assert str(info.value) == "CollectConfig.ddpg_her.gamma: must be in [0, 1], got 2.0"
    with pytest.raises(ConfigError, match=r"^CollectConfig.ddpg_her.lr: unknown field; known: "):
        CollectConfig(behaviour="ddpg-her", ddpg_her={"lr": 1e-3})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^CollectConfig.ddpg_her: only applies to behaviour ddpg-her, not sac"):
        CollectConfig(behaviour="sac", ddpg_her={"gamma": 0.9})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^CollectConfig.ddpg_her: must be a mapping"):
        CollectConfig(behaviour="ddpg-her", ddpg_her=[1])  # type: ignore[arg-type]


def test_collect_config_edges_accepted() -> None:
    c = CollectConfig(episodes=1, seed=0, workers=1, timesteps=1)
    assert (c.episodes, c.workers, c.timesteps) == (1, 1, 1)


# -- DatasetRef -----------------------------------------------------------------------------
def test_dataset_ref_fields() -> None:
    ref = DatasetRef(path="d.h5", task="FetchPushDense", collect=CollectConfig(episodes=4))
    assert (ref.path, ref.task, ref.collect) == ("d.h5", "FetchPushDense", CollectConfig(episodes=4))
    assert DatasetRef(path="d.h5", task="FetchReachDense").collect is None


@pytest.mark.parametrize("path", ["", None, 3, b"d.h5"])
def test_dataset_ref_rejects_bad_paths(path: Any) -> None:
    with pytest.raises(ConfigError) as info:
        DatasetRef(path=path, task="FetchReachDense")
    assert str(info.value) == f"DatasetRef.path: must be a non-empty path, got {path!r}"


@pytest.mark.parametrize(
    ("fields", "prefix"),
    [
        ({"task": ""}, "DatasetRef.task: "),
        ({"task": 5}, "DatasetRef.task: "),
        ({"collect": {"episodes": 4}}, "DatasetRef.collect: "),
    ],
)
def test_dataset_ref_validates_task_and_collect(fields: dict[str, Any], prefix: str) -> None:
    with pytest.raises(ConfigError) as info:
        DatasetRef(**{"path": "d.h5", "task": "FetchReachDense", **fields})
    assert str(info.value).startswith(prefix)


# -- RunSpec --------------------------------------------------------------------------------
def test_run_spec_defaults() -> None:
    spec = RunSpec(dataset=REF, distill=None, cvae=CVAEConfig(), steps=5)
    assert spec.policy == PolicyConfig()
    assert spec.evaluation == EvaluationConfig()
    assert (spec.eval_every, spec.seed) == (0, 0)


def test_run_spec_requires_its_parts() -> None:
    with pytest.raises(TypeError):
        RunSpec(dataset=REF, cvae=CVAEConfig(), steps=5)  # type: ignore[call-arg]  # distill has no default
    with pytest.raises(TypeError):
        RunSpec(dataset=REF, distill=None, cvae=CVAEConfig())  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        RunSpec(REF, None, CVAEConfig(), steps=5)  # type: ignore[misc]  # keyword-only


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("dataset", "reach.h5", "RunSpec.dataset: must be a DatasetRef, got 'reach.h5'"),
        ("dataset", {"path": "reach.h5"}, "RunSpec.dataset: must be a DatasetRef, got {'path': 'reach.h5'}"),
        ("distill", {"alpha": 0.5}, "RunSpec.distill: must be a DistillConfig or None, got {'alpha': 0.5}"),
        ("cvae", None, "RunSpec.cvae: must be a CVAEConfig or a CoupledCVAEConfig, got None"),
        (
            "cvae",
            {"fixed_steps": 3},
            "RunSpec.cvae: must be a CVAEConfig or a CoupledCVAEConfig, got {'fixed_steps': 3}",
        ),
        ("policy", None, "RunSpec.policy: must be a PolicyConfig, got None"),
        ("policy", {"gamma": 0.9}, "RunSpec.policy: must be a PolicyConfig, got {'gamma': 0.9}"),
        ("evaluation", None, "RunSpec.evaluation: must be an EvaluationConfig, got None"),
        ("steps", 0, "RunSpec.steps: must be an integer ≥ 1, got 0"),
        ("steps", 10.0, "RunSpec.steps: must be an integer ≥ 1, got 10.0"),
        ("steps", True, "RunSpec.steps: must be an integer ≥ 1, got True"),
        ("eval_every", -1, "RunSpec.eval_every: must be an integer ≥ 0, got -1"),
        ("eval_every", "10", "RunSpec.eval_every: must be an integer ≥ 0, got '10'"),
        ("seed", -1, "RunSpec.seed: must be an integer ≥ 0, got -1"),
        ("seed", math.inf, "RunSpec.seed: must be an integer ≥ 0, got inf"),
    ],
)
def test_run_spec_rejects(field: str, value: Any, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        _spec(**{field: value})
    assert str(info.value) == message
    assert (info.value.owner, info.value.field) == ("RunSpec", field)


def test_run_spec_edges_accepted() -> None:
    spec = _spec(steps=1, eval_every=0, seed=0)
    assert (spec.steps, spec.eval_every) == (1, 0)
    assert _spec(eval_every=1000).eval_every == 1000  # larger than steps: only the final evaluation


def test_coupled_run_must_not_distil() -> None:
    with pytest.raises(ConfigError) as info:
        _spec(cvae=CoupledCVAEConfig(), distill=DistillConfig())
    err = info.value
    assert (err.owner, err.field) == ("RunSpec", "distill")
    assert str(err) == "RunSpec.distill: must be None for the coupled baseline (its CVAE trains on D_full)"
    assert _spec(cvae=CoupledCVAEConfig(), distill=None).mode == "coupled"


def test_mode() -> None:
    assert _spec().mode == "decoupled"
    assert _spec(distill=None).mode == "decoupled"  # CVAE on D_full, still from the registry
    assert _spec(cvae=CoupledCVAEConfig(), distill=None).mode == "coupled"


def test_run_spec_is_frozen_and_picklable() -> None:
    spec = _spec()
    with pytest.raises(AttributeError):
        spec.steps = 5  # type: ignore[misc]
    assert pickle.loads(pickle.dumps(spec)) == spec


@pytest.mark.parametrize(
    "spec",
    [
        _spec(
            dataset=DatasetRef(path="d.h5", task="FetchReachDense", collect=CollectConfig(episodes=4, workers=2)),
            cvae=CVAEConfig(fixed_steps=20, hidden_units=(16, 8), optimizer_kwargs={"weight_decay": 1e-4}),
            policy=PolicyConfig(gamma=0.95, clip_grad_norm=1.0),
            evaluation=EvaluationConfig(n_seeds=2, n_episodes=1, vectorization="sync"),
            eval_every=5,
            seed=3,
        ),
        _spec(distill=None, cvae=CoupledCVAEConfig(hidden_units=(16,), warmup_steps=4)),
    ],
    ids=["decoupled", "coupled"],
)
def test_to_dict_is_json_and_describes_every_part(spec: RunSpec) -> None:
    d = spec.to_dict()
    back = json.loads(json.dumps(d))  # JSON-able: no tuples, no dataclasses
    assert back == d
    assert set(d) == {
        "dataset",
        "distill",
        "cvae",
        "mode",
        "policy",
        "evaluation",
        "steps",
        "eval_every",
        "seed",
        "reuse_cvae",
    }
    assert d["mode"] == spec.mode
    assert (d["steps"], d["eval_every"], d["seed"]) == (spec.steps, spec.eval_every, spec.seed)
    assert d["reuse_cvae"] is spec.reuse_cvae is True
    assert d["dataset"]["path"] == spec.dataset.path
    assert d["dataset"]["task"] == spec.dataset.task
    collect = spec.dataset.collect
    assert d["dataset"]["collect"] == (None if collect is None else collect.to_dict())
    # each part rebuilds into the stage's own config
    assert type(spec.cvae).from_dict(back["cvae"]) == spec.cvae
    assert PolicyConfig.from_dict(back["policy"]) == spec.policy
    assert EvaluationConfig.from_dict(back["evaluation"]) == spec.evaluation
    if spec.distill is None:
        assert d["distill"] is None
    else:
        assert DistillConfig.from_dict(back["distill"]) == spec.distill


def test_to_dict_differs_when_a_part_differs() -> None:
    assert _spec(seed=1).to_dict() != _spec(seed=2).to_dict()
    assert _spec(policy=PolicyConfig(gamma=0.9)).to_dict()["policy"]["gamma"] == 0.9
    assert _spec().to_dict()["dataset"]["collect"] is None
