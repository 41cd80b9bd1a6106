"""A study that finishes with no COMPLETE trial: its summary, exit 0 (all pruned) or 1 (all failed),
held-out tests skipped with one line; ``test``, ``export --best`` and ``retrain`` then name the reason."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import optuna
import pytest
import yaml
from typer.testing import CliRunner

from autorl.cli import app

PRUNE_ALL = {"name": "ThresholdPruner", "kwargs": {"lower": 1.0e9}}  # every first report is below it


def _spec(tmp_path: Path, spec_data: Any, *, batch: int, pruner: dict[str, Any] | None = None) -> tuple[str, str]:
    data = spec_data(
        budget={
            "policy_steps": 20,
            "eval_every": 10,
            "eval_seeds": 1,
            "eval_episodes": 2,
            "n_trials": 4,
            "batch": batch,
        },
        evaluation={"test_top_k": 2, "test_seeds": [100], "test_episodes": 1},
    )
    if pruner is not None:
        data["pruner"] = pruner
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path), data["storage"]["url"]


def _after(url: str) -> list[optuna.trial.FrozenTrial]:
    return optuna.load_study(study_name="tiny", storage=url).get_trials()


@pytest.mark.parametrize("batch", [1, 2])
def test_a_study_whose_trials_are_all_pruned_ends_with_its_summary_and_exit_0(
    tmp_path: Path, spec_data: Any, batch: int
) -> None:
    spec, url = _spec(tmp_path, spec_data, batch=batch, pruner=PRUNE_ALL)
    res = CliRunner().invoke(app, ["optimize", spec])
    assert res.exit_code == 0, res.output
    assert "error" not in res.stderr
    assert "0 / 4 / 0" in res.stdout  # complete / pruned / failed
    assert "has no COMPLETE trial: 4 pruned (by ThresholdPruner), 0 failed: held-out tests skipped" in res.stdout
    assert "To try: a gentler pruner" in res.stdout
    assert [t.state for t in _after(url)] == [optuna.trial.TrialState.PRUNED] * 4
    for args, what in (
        (["test", "tiny", "--storage", url], "nothing to test"),
        (["export", "tiny", "--best", "--out", str(tmp_path / "out"), "--storage", url], "nothing to export"),
        (["retrain", "tiny", "--trial", "0", "--storage", url], "trial 0 is PRUNED"),
    ):
        out = CliRunner().invoke(app, args)
        lines = [line for line in out.stderr.splitlines() if line.strip()]
        assert out.exit_code == 2, (args, out.output)
        assert len(lines) == 1 and "has no COMPLETE trial: 4 pruned (by ThresholdPruner), 0 failed" in lines[0]
        assert what in lines[0], lines[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("batch", [1, 2])
def test_a_study_whose_trials_all_fail_ends_with_the_root_cause_and_exit_1(
    tmp_path: Path, spec_data: Any, batch: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    def boom(*_a: Any, **_k: Any) -> Any:
        raise RuntimeError("the simulator is gone")

    if batch == 1:
        monkeypatch.setattr("autorl.study._objective.run", boom)
    else:
        monkeypatch.setattr("autorl.study._batched.prepare_cvae", boom)  # each asked trial fails
    spec, url = _spec(tmp_path, spec_data, batch=batch)
    # one thread: no side-by-side CVAE in a child process, which the monkeypatch would not reach
    res = CliRunner().invoke(app, ["optimize", spec, "--threads", "1"])
    assert res.exit_code == 1, res.output
    lines = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert lines == ["error: every trial failed (RuntimeError: the simulator is gone); fix it and rerun"], (
        res.stderr,
        res.exception,
    )
    assert "Traceback" not in res.stderr.split("error:")[-1]
    trials = _after(url)
    assert len(trials) == 4 and all(t.state == optuna.trial.TrialState.FAIL for t in trials)  # the budget ends it
    assert {t.user_attrs["fail_reason"] for t in trials} == {"RuntimeError: the simulator is gone"}
    out = CliRunner().invoke(app, ["test", "tiny", "--storage", url])
    assert out.exit_code == 2
    assert "0 pruned, 4 failed (RuntimeError: the simulator is gone): nothing to test" in out.stderr
