"""Study specs (autorl.study._spec): every rejected case names its key path.

That a rejected spec touches no database is checked through ``autorl optimize`` in tests/cli/test_study.py.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from autorl.errors import SpecError
from autorl.study import load_spec, parse_spec
from autorl.study._space import CategoricalParam, FloatParam
from autorl.study._spec import BUDGET_PRESETS

BASE: dict[str, Any] = {"name": "t", "task": "FetchReachDense"}


def _with(**sections: Any) -> dict[str, Any]:
    return {**BASE, **sections}


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (_with(latent={"delta": 1.5}), "latent.delta: must be in [0, 1), got 1.5"),
        (_with(latent={"delta": -0.1}), "latent.delta: must be in [0, 1), got -0.1"),
        (
            _with(latent={"delta": {"type": "float", "low": 0.01, "high": 2.0}}),
            "latent.delta: must be in [0, 1), got 2.0",
        ),
        (_with(latent={"delta": "abc"}), "latent.delta: must be in [0, 1), got 'abc'"),
        (_with(latent={"window": 0}), "latent.window: must be an integer ≥ 1, got 0"),
        (_with(latent={"window": 2.5}), "latent.window: must be an integer ≥ 1, got 2.5"),
        (
            _with(latent={"patience": {"type": "categorical", "choices": [2, 0]}}),
            "latent.patience: must be an integer ≥ 1, got 0",
        ),
        (_with(latent={"alpha": 1.2}), "latent.alpha: must be in (0, 1], got 1.2"),
        (_with(latent={"max_steps": 10, "fixed_steps": 10}), "latent.fixed_steps: must be None when max_steps is set"),
        (_with(latent={"delta": {"type": "float", "low": 0.5, "high": 0.1}}), "latent.delta: low (0.5) must be below"),
        (_with(latent={"delta": {"type": "flot", "low": 0.1, "high": 0.2}}), "latent.delta: a distribution needs type"),
        (_with(latent={"delta": {"type": "float", "low": 0.1}}), "latent.delta: high: Field required"),
        (_with(latnt={}), "latnt: unknown key"),
        (_with(latent={"detla": 0.1}), "latent.detla: unknown parameter; known: "),
        (_with(task="FetchFoo"), "task: unknown task 'FetchFoo'"),
        (_with(name="bad name!"), "name: must be"),
        (_with(budget={"policy_steps": "many"}), "budget.policy_steps: Input should be a valid integer"),
        (_with(budget={"policy_steps": 0}), "budget.policy_steps: Input should be greater than or equal to 1"),
        (_with(budget={"preset": "huge"}), "budget.preset:"),
        (_with(budget={"precision": "fp16"}), "budget.precision: Input should be 'auto', 'fp32' or 'bf16'"),
        (_with(distill={"tau": 0}), "distill.tau: must be a number > 0, got 0"),
        (_with(distill={"alpha": 0.5}), "distill.alpha: unknown key; known: k, w_tq"),
        (_with(distill={"k": 0}), "distill.k: must be an integer ≥ 1, got 0"),
        (_with(policy={"gamma": 1.5}), "policy.gamma: must be in (0, 1], got 1.5"),
        (_with(policy={"foo": 1}), "policy.foo: unknown parameter; known: "),
        (
            _with(dataset={"collect": {"behaviour": "human"}}),
            "dataset.collect.behaviour: must be one of scripted, ddpg-her",
        ),
        (
            _with(policy={"actor_learning_rate": {"type": "float", "low": -1, "high": 1e-3}}),
            "policy.actor_learning_rate: must be a number > 0, got -1",
        ),
        (_with(sampler={"name": "TPESampler", "kw": {}}), "sampler.kw: unknown key"),
        (_with(storage={"heartbeat_interval": 0}), "storage.heartbeat_interval:"),
    ],
)
def test_rejected_with_key_path(data: dict[str, Any], expected: str) -> None:
    with pytest.raises(SpecError) as info:
        parse_spec(data, source="s.yaml")
    msg = str(info.value)
    assert msg.startswith("s.yaml: ")
    assert expected in msg, msg
    assert "\n" not in msg


def test_valid_spec_and_search_values() -> None:
    spec = parse_spec(
        _with(
            task="FetchReachDense-v3",
            latent={"delta": {"type": "categorical", "choices": [0.03, 0.1]}, "window": 200},
            policy={"actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True}, "gamma": 0.98},
        )
    )
    assert spec.task == "FetchReachDense"
    assert isinstance(spec.latent["delta"], CategoricalParam)
    assert isinstance(spec.policy["actor_learning_rate"], FloatParam)
    assert spec.searched_latent() == ["delta"]
    assert spec.storage_url == "sqlite:///studies/t.db"
    assert spec.budget.resolved("policy_steps") == BUDGET_PRESETS["smoke"]["policy_steps"]
    assert spec.budget.precision == "auto"  # bf16 only where the hardware runs it (resolve_precision)


def test_shipped_specs_parse() -> None:
    root = Path(__file__).resolve().parents[2] / "studies"
    specs = sorted(root.glob("*.yaml"))
    assert specs, "studies/ ships specs"
    for p in specs:
        data = yaml.safe_load(p.read_text())
        if "reproduce" in data:  # reproduction specs have their own schema
            continue
        parse_spec(data, source=str(p))


def test_committed_datasets_match_the_fingerprints_their_specs_pin() -> None:
    """A spec that names a committed dataset by fingerprint (hopper, inverted-double-pendulum) gets
    that file: the run stage's own check (``ensure_dataset``) accepts it, so a changed or re-collected
    file is caught here rather than at run time."""
    from dataclasses import replace

    from autorl.run import ensure_dataset

    repo = Path(__file__).resolve().parents[2]
    pinned = []
    for p in sorted((repo / "studies").glob("*.yaml")):
        data = yaml.safe_load(p.read_text())
        if "reproduce" in data or not (data.get("dataset") or {}).get("fingerprint"):
            continue
        ref = parse_spec(data, source=str(p)).dataset_ref
        if (repo / ref.path).is_file():
            pinned.append(p.name)
            got = ensure_dataset(replace(ref, path=str(repo / ref.path)), progress=False).fingerprint()
            assert got == ref.fingerprint, p.name
    assert {"hopper.yaml", "inverted-double-pendulum.yaml"} <= set(pinned)


def test_bad_kwargs_rejected_at_parse_time() -> None:
    with pytest.raises(SpecError, match=r"sampler\.kwargs: TPESampler"):
        parse_spec(_with(sampler={"name": "TPESampler", "kwargs": {"bogus": 1}}))
    with pytest.raises(SpecError, match="wrapped_pruner"):
        parse_spec(_with(pruner={"name": "PatientPruner", "kwargs": {"patience": 1}}))
    spec = parse_spec(
        _with(pruner={"name": "PatientPruner", "kwargs": {"patience": 1, "wrapped_pruner": {"name": "MedianPruner"}}})
    )
    assert spec.pruner.name == "PatientPruner"


def test_missing_and_invalid_yaml(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="no such study spec"):
        load_spec(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(SpecError, match="not valid YAML"):
        load_spec(bad)


def test_torch_threads_share_the_usable_cores_and_reproducible_fixes_one(monkeypatch: pytest.MonkeyPatch) -> None:
    import autorl.study._spec as spec_module
    from autorl.study._spec import BudgetSpec

    monkeypatch.setattr(spec_module, "usable_cores", lambda: 8)
    assert BudgetSpec().torch_threads() == 8
    assert BudgetSpec().torch_threads(3) == 2  # 8 cores among 3 local workers
    assert BudgetSpec().torch_threads(16) == 1
    assert BudgetSpec(reproducible=True).torch_threads() == 1
    assert BudgetSpec(reproducible=True, threads=4).torch_threads() == 4  # fixed, as given
    assert BudgetSpec(threads=3).torch_threads(2) == 3
