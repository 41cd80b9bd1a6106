"""``autorl test | export | retrain`` (and ``evaluate`` on an exported ``.d3``) in-process via CliRunner.

Bad input: one ``error: …`` line and exit 2, before anything is written. The ``slow`` test
runs a tiny real study whose objective keeps its policies (as the lead wires it), then the
three commands, and checks that evaluating the exported ``policy.d3`` on the test seeds gives
the stored test score exactly.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import optuna
import pytest
from typer.testing import CliRunner

from autorl.cli import app
from autorl.cli._outputs import parse_seeds
from autorl.errors import SpecError
from autorl.latent import InMemoryArtifactStore
from autorl.run import RunRecord
from autorl.study import Objective, StudySpec
from autorl.study._identity import redacted_spec
from autorl.study.outputs._keep import keep_policy


class KeepingObjective(Objective):
    def account(self, trial: optuna.Trial, record: RunRecord, *, pruned_at: int | None) -> float:
        value = super().account(trial, record, pruned_at=pruned_at)
        keep_policy(trial, record.policy, artifact_store=self.registry.store, config=record.spec.policy)
        return value


def _invoke(*args: str) -> Any:
    return CliRunner().invoke(app, [str(a) for a in args])


def test_parse_seeds() -> None:
    assert parse_seeds(None) is None
    assert parse_seeds("100,101, 105") == (100, 101, 105)
    assert parse_seeds("100-103,7") == (100, 101, 102, 103, 7)
    for bad in ("x", "5-2", "1,,2"):
        with pytest.raises(SpecError, match=r"^--seeds: expected integers or ranges like 100-109"):
            parse_seeds(bad)


@pytest.fixture
def stored(tiny_spec: StudySpec) -> str:
    """A study (no trials run) with its spec stored, as `autorl optimize` leaves it."""
    study = optuna.create_study(study_name="tiny", storage=tiny_spec.storage_url, direction="maximize")
    study.set_user_attr("spec", redacted_spec(tiny_spec))
    trial = study.ask()

    class Fake:
        def save_d3(self, path: Path) -> None:
            Path(path).write_bytes(b"x")

    keep_policy(trial, Fake(), artifact_store=InMemoryArtifactStore())  # type: ignore[arg-type]
    study.tell(trial, 1.0)
    return tiny_spec.storage_url


def test_commands_refuse_bad_input_in_one_line(stored: str, tmp_path: Path) -> None:
    cases = [
        (["export", "tiny", "--out", tmp_path / "e"], "error: give exactly one of --trial N or --best"),
        (["export", "tiny", "--trial", 0, "--best", "--out", tmp_path / "e"], "error: give exactly one"),
        (["test", "tiny", "--seeds", "0,100"], "error: --seeds: must be disjoint from the tuning seeds 0, got 0, 100"),
        (["test", "tiny", "--seeds", "a"], "error: --seeds: expected integers or ranges like 100-109, got 'a'"),
        (["test", "tiny", "--top-k", 0], "error: top_k: must be an integer ≥ 1, got 0"),
        (["test", "tiny", "--vectorization", "gpu"], "error: --vectorization: must be auto, sync or async"),
        (["test", "nope"], "error: no study 'nope' in sqlite:///"),
        (["retrain", "tiny", "--trial", 0, "--train-seeds", 0], "error: train_seeds: must be an integer ≥ 1, got 0"),
        (["retrain", "tiny", "--trial", 5], "error: study 'tiny' has no trial 5"),
    ]
    for args, expected in cases:
        res = _invoke(*args, "--storage", stored)
        assert res.exit_code == 2, (args, res.output)
        assert res.stderr.startswith(expected), (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "e").exists()
    missing = _invoke("test", "tiny", "--storage", f"sqlite:///{tmp_path}/none.db")
    assert missing.exit_code == 2 and "no such database file" in missing.stderr
    assert not (tmp_path / "none.db").exists()
    down = _invoke("retrain", "tiny", "--trial", 0, "--storage", "postgresql://nobody:secret@127.0.0.1:1/x")
    assert down.exit_code == 2 and down.stderr.startswith("error: storage: cannot open postgresql://nobody:***@")
    assert "secret" not in down.stderr and len(down.stderr.strip().splitlines()) == 1


def test_a_study_without_a_stored_spec_needs_spec(tmp_path: Path, tiny_spec: StudySpec) -> None:
    url = f"sqlite:///{tmp_path}/bare.db"
    optuna.create_study(study_name="bare", storage=url)
    res = _invoke("test", "bare", "--storage", url)
    assert res.exit_code == 2
    assert (
        res.stderr.strip()
        == "error: study 'bare' stores no spec (it was not created by `autorl optimize`); pass --spec FILE"
    )


def test_export_refuses_to_write_into_the_artifact_store(stored: str, tiny_spec: StudySpec) -> None:
    res = _invoke("export", "tiny", "--best", "--out", tiny_spec.artifacts_dir, "--storage", stored)
    assert res.exit_code == 2 and "would overwrite the input" in res.stderr


@pytest.mark.slow
def test_test_export_evaluate_retrain(tiny_spec: StudySpec, tmp_path: Path) -> None:
    spec = tiny_spec
    url = spec.storage_url
    study = optuna.create_study(study_name="tiny", storage=url, direction="maximize")
    study.set_user_attr("spec", redacted_spec(spec))
    objective = KeepingObjective(spec, vectorization="sync")
    try:
        study.optimize(objective, n_trials=2)
    finally:
        objective.close()

    res = _invoke("test", "tiny", "--top-k", 2, "--seeds", "100-101", "--episodes", 2, "--storage", url, "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [r["test_seeds"] for r in doc["tested"]] == [[100, 101]] * 2
    best = doc["best_on_tuning"]
    stored = next(r for r in doc["trials"] if r["trial"] == best)["test_reward_mean"]
    assert optuna.load_study(study_name="tiny", storage=url).metric_names == ["eval_reward"]

    out = tmp_path / "export"
    res = _invoke("export", "tiny", "--best", "--out", out, "--storage", url)
    assert res.exit_code == 0, res.output
    assert f"wrote {out}/policy.d3" in res.stdout
    again = _invoke("export", "tiny", "--best", "--out", out, "--storage", url)
    assert again.exit_code == 2 and "is not empty; choose another directory or pass --force" in again.stderr

    # the exported .d3 on the test seeds (autorl test's protocol, default vectorisation) → the stored score
    res = _invoke("evaluate", out / "policy.d3", "--seeds", 2, "--eval-seed", 100, "--episodes", 2, "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["reward_mean"] == stored
    res = _invoke("evaluate", out, "--seeds", 2, "--eval-seed", 100, "--episodes", 2, "--json")  # the directory too
    assert res.exit_code == 0 and json.loads(res.stdout)["reward_mean"] == stored

    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "policy.d3").write_bytes((out / "policy.d3").read_bytes())  # without its model card
    res = _invoke("evaluate", bare / "policy.d3", "--seeds", 1, "--episodes", 1)
    assert res.exit_code == 2 and "does not record its task" in res.stderr and "pass the task (--task)" in res.stderr
    res = _invoke("evaluate", bare / "policy.d3", "--task", "FetchReachDense", "--seeds", 2, "--eval-seed", 100)
    assert res.exit_code == 0, res.output

    figure = tmp_path / "retrain.html"
    args = ["retrain", "tiny", "--trial", best, "--train-seeds", 2, "--workers", 2, "--seeds", "100-101"]
    res = _invoke(*args, "--episodes", 2, "--figure", figure, "--storage", url, "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [r["train_seed"] for r in doc["runs"]] == [1000, 1001]
    assert all(r["cvae_reused"] for r in doc["runs"]) and doc["study_test"] == stored
    assert len(doc["ci"]) == 2 and doc["figure"] == str(figure)
    html = figure.read_text()
    assert html.count("plotly.js v") == 1 and "<script src=" not in html and 'src="https://' not in html  # offline
    trial = optuna.load_study(study_name="tiny", storage=url).trials[best]
    assert trial.user_attrs["retrain_rewards"] == [r["test_reward_mean"] for r in doc["runs"]]
