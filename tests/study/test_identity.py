"""A study never mixes two specs or datasets silently (autorl.study._identity and the runner's checks)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import optuna
import pytest
import yaml
from typer.testing import CliRunner

from autorl.cli import app
from autorl.data import load_dataset, make_synthetic_dataset, save_dataset
from autorl.errors import SpecError
from autorl.study import parse_spec, run_study, spec_hash
from autorl.study._identity import redacted_spec, spec_changed_message, spec_diff, spec_identity

BASE: dict[str, Any] = {
    "name": "t",
    "task": "FetchReachDense",
    "policy": {"actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True}},
    "budget": {"preset": "smoke"},
}
FIX = "start a new study (--study-name) or pass --allow-spec-change"


def _spec(**changes: Any) -> Any:
    data = yaml.safe_load(yaml.safe_dump(BASE))
    for path, value in changes.items():
        *parents, leaf = path.split("__")
        node = data
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return parse_spec(data)


@pytest.mark.parametrize(
    "change",
    [
        {"name": "other"},
        {"storage__url": "postgresql://autorl:secret@db/autorl"},
        {"storage__url": "postgresql://autorl:another@db/autorl"},
        {"storage__artifacts": "/shared/autorl"},
        {"dataset__path": "/data/reach.h5"},
        {"base_dir": "/somewhere"},
        {"budget__n_trials": 50},
        {"budget__timeout": 3600},
        {"budget__policy_steps": 600},  # the smoke preset's own value, given explicitly
    ],
)
def test_run_time_fields_do_not_change_the_hash(change: dict[str, Any]) -> None:
    assert spec_hash(_spec(**change)) == spec_hash(_spec())


@pytest.mark.parametrize(
    "change",
    [
        {"seed": 1},
        {"task": "FetchPushDense"},
        {"budget__policy_steps": 800},
        {"budget__preset": "cpu"},
        {"latent__delta": 0.1},
        {"distill__k": 7},
        {"policy__gamma": 0.9},
        {"sampler": {"name": "TPESampler", "kwargs": {"seed": 3}}},
        {"pruner__name": "NopPruner"},
        {"storage__grace_period": 30},  # every worker must agree when a heartbeat is stale
    ],
)
def test_what_a_trial_does_changes_the_hash(change: dict[str, Any]) -> None:
    assert spec_hash(_spec(**change)) != spec_hash(_spec())


def test_the_diff_is_one_readable_line() -> None:
    old = _spec(budget__policy_steps=600)
    new = _spec(policy__actor_learning_rate={"type": "float", "low": 1e-5, "high": 1e-2, "log": True})
    new = new.with_overrides(budget={"policy_steps": 800})
    diff = spec_diff(spec_identity(old), spec_identity(new))
    assert spec_changed_message(diff) == (
        "spec changed since the study was created: policy.actor_learning_rate.high 0.001 → 0.01; "
        f"budget.policy_steps 600 → 800; {FIX}"
    )
    added = spec_diff(spec_identity(old), spec_identity(_spec(policy__gamma=0.9)))
    assert added == ["policy.gamma (absent) → 0.9"]


def test_the_stored_spec_hides_the_password() -> None:
    stored = redacted_spec(_spec(storage__url="postgresql://autorl:secret@db:5432/autorl"))
    assert stored["storage"]["url"] == "postgresql://autorl:***@db:5432/autorl"
    assert "secret" not in str(stored)


# -- through the runner and the CLI, on a tiny real study -------------------------------------
def _changed(data: dict[str, Any]) -> dict[str, Any]:
    data = yaml.safe_load(yaml.safe_dump(data))
    data["policy"]["actor_learning_rate"]["high"] = 0.01
    data["budget"]["policy_steps"] = 30
    return data


def test_resuming_or_joining_with_another_spec_is_refused_unless_allowed(spec_data: Any, tmp_path: Path) -> None:
    data = spec_data()
    spec = parse_spec(data)
    study = run_study(spec, n_trials=1, progress=False)
    attrs = study.user_attrs
    assert attrs["spec_hash"] == spec_hash(spec)
    assert attrs["dataset_fingerprint"] == load_dataset(spec.dataset_path).fingerprint()
    assert "spec_changes" not in attrs
    expected = (
        "spec changed since the study was created: policy.actor_learning_rate.high 0.001 → 0.01; "
        f"budget.policy_steps 20 → 30; {FIX}"
    )
    changed = parse_spec(_changed(data))
    with pytest.raises(SpecError) as info:
        run_study(changed, n_trials=2, progress=False)
    assert str(info.value) == expected
    path = tmp_path / "changed.yaml"
    path.write_text(yaml.safe_dump(_changed(data)))
    for args in (
        ["optimize", str(path), "--n-trials", "2"],
        ["worker", str(path), "--storage", spec.storage_url, "--n-trials", "2"],
    ):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2, res.output
        assert res.stderr.splitlines() == [f"error: {expected}"]
    assert len(run_study(spec, progress=False, n_trials=1).trials) == 1  # no trial ran meanwhile
    # allowed: recorded, and the changed spec is now the study's
    allowed = run_study(changed, n_trials=1, progress=False, allow_spec_change=True)
    attrs = allowed.user_attrs
    assert attrs["spec_hash"] == spec_hash(changed)
    [change] = attrs["spec_changes"]
    assert change["old_hash"] == spec_hash(spec) and change["new_hash"] == spec_hash(changed)
    assert change["diff"] == ["policy.actor_learning_rate.high 0.001 → 0.01", "budget.policy_steps 20 → 30"]
    assert change["at"].endswith("+00:00")
    with pytest.raises(SpecError, match=r"actor_learning_rate\.high 0\.01 → 0\.001"):
        run_study(spec, n_trials=1, progress=False)


def test_resuming_with_another_dataset_is_refused(spec_data: Any, reach_h5: Path, tmp_path: Path) -> None:
    data_path = tmp_path / "mine.h5"
    shutil.copy(reach_h5, data_path)
    spec = parse_spec({**spec_data(), "dataset": {"path": str(data_path)}})
    run_study(spec, n_trials=1, progress=False)
    old = load_dataset(data_path).fingerprint()
    other = make_synthetic_dataset(task="FetchReachDense", n_episodes=8, seed=5)
    save_dataset(other, data_path)  # someone re-collected it in place
    with pytest.raises(SpecError) as info:
        run_study(spec, n_trials=2, progress=False)
    assert str(info.value) == (
        f"dataset changed since the study was created: {data_path} fingerprint {old[:12]}… → "
        f"{other.fingerprint()[:12]}…; {FIX}"
    )
    allowed = run_study(spec, n_trials=1, progress=False, allow_spec_change=True)
    [change] = allowed.user_attrs["spec_changes"]
    assert (change["old_dataset_fingerprint"], change["new_dataset_fingerprint"]) == (old, other.fingerprint())
    assert change["diff"] == []
    assert allowed.user_attrs["dataset_fingerprint"] == other.fingerprint()


def test_a_study_from_an_older_autorl_is_compared_by_its_stored_spec(spec_data: Any) -> None:
    data = spec_data()
    spec = parse_spec(data)
    study = optuna.create_study(study_name="tiny", storage=spec.storage_url, direction="maximize")
    study.set_user_attr("spec", spec.model_dump(mode="json"))  # all autorl stored before spec_hash existed
    with pytest.raises(SpecError, match=r"^spec changed since the study was created: policy\.actor_learning_rate"):
        run_study(parse_spec(_changed(data)), n_trials=1, progress=False)
    assert study.get_trials() == []
