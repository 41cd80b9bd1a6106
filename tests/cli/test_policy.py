"""``autorl train`` / ``autorl evaluate`` in-process via Typer's CliRunner."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import autorl.cli._policy  # noqa: F401  (registers the commands even before cli/__init__ lists them)
from autorl.cli import app
from autorl.data import OfflineDataset, save_dataset
from autorl.latent._artifact import CVAEArtifact

runner = CliRunner()
SMALL = ["--param", "batch_size=16", "--param", "actor_hidden_size=16", "--param", "critic_hidden_size=16"]
EVAL = ["--seeds", "2", "--episodes", "1", "--vectorization", "sync", "--n-envs", "2"]


@pytest.fixture
def dataset_path(tmp_path: Path, reach_dataset: OfflineDataset) -> Path:
    path = tmp_path / "reach.h5"
    save_dataset(reach_dataset, path)
    return path


def test_train_coupled_then_evaluate(dataset_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = runner.invoke(
        app,
        [
            "train",
            "--dataset",
            str(dataset_path),
            "--coupled",
            "--steps",
            "8",
            "--eval-every",
            "2",
            "--out",
            str(out),
            *SMALL,
            *EVAL,
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["steps"] == 8 and doc["warmup_steps"] == 4 and doc["mode"] == "coupled"
    assert doc["seconds"] > 0 and Path(doc["checkpoint"]).is_file()
    assert doc["final_eval"]["n_seeds"] == 2 and len(doc["final_eval"]["per_seed"]) == 2
    assert doc["config"]["batch_size"] == 16

    ev = runner.invoke(app, ["evaluate", doc["checkpoint"], "--task", "FetchReachDense", *EVAL, "--json"])
    assert ev.exit_code == 0, ev.output
    got = json.loads(ev.stdout)
    for key in ("reward_mean", "reward_std", "success_rate", "per_seed", "n_seeds", "n_episodes"):
        assert key in got
    assert got["episode_rewards"] == doc["final_eval"]["episode_rewards"]
    human = runner.invoke(app, ["evaluate", str(out), *EVAL])
    assert human.exit_code == 0 and "reward" in human.stdout


def test_train_decoupled_loads_the_cvae_from_the_registry(
    dataset_path: Path, tmp_path: Path, artifact: CVAEArtifact, monkeypatch: pytest.MonkeyPatch
) -> None:
    import autorl.latent

    opened: list[tuple[str, str]] = []

    class FakeRegistry:
        def __init__(self, storage: str, artifacts: str) -> None:
            opened.append((storage, artifacts))

        def __enter__(self) -> FakeRegistry:
            return self

        def __exit__(self, *exc: Any) -> None:
            pass

        def load(self, key: str) -> CVAEArtifact:
            assert key == artifact.key
            return artifact

    monkeypatch.setattr(autorl.latent, "CVAERegistry", FakeRegistry)
    res = runner.invoke(
        app,
        [
            "train",
            "--dataset",
            str(dataset_path),
            "--cvae",
            artifact.key,
            "--storage",
            "sqlite:///x.db",
            "--artifacts",
            "arts",
            "--steps",
            "4",
            "--out",
            str(tmp_path / "dec"),
            *SMALL,
            *EVAL,
        ],
    )
    assert res.exit_code == 0, res.output
    assert opened == [("sqlite:///x.db", "arts")]
    assert "decoupled PLAS: 4 steps" in res.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--steps", "2"], "exactly one of --cvae KEY"),
        (["--steps", "2", "--coupled", "--cvae", "ab"], "exactly one of --cvae KEY"),
        (["--steps", "2", "--cvae", "ab"], "--cvae needs --storage"),
        (["--steps", "2", "--coupled", "--param", "gamma=2"], "PolicyConfig.gamma: must be in (0, 1]"),
        (["--steps", "2", "--coupled", "--param", "nope=1"], "PolicyConfig.nope: unknown field; known: "),
        (["--steps", "2", "--coupled", "--param", "gamma"], "expected NAME=VALUE"),
        (["--steps", "0", "--coupled"], "steps must be a positive integer"),
    ],
)
def test_user_mistakes_are_one_line_errors(dataset_path: Path, tmp_path: Path, args: list[str], message: str) -> None:
    res = runner.invoke(app, ["train", "--dataset", str(dataset_path), "--out", str(tmp_path / "o"), *args])
    assert res.exit_code == 2, res.output
    assert message in res.stderr
    assert "Traceback" not in res.output


def test_evaluate_missing_checkpoint(tmp_path: Path) -> None:
    res = runner.invoke(app, ["evaluate", str(tmp_path / "nope.zip")])
    assert res.exit_code == 2
    assert "no such checkpoint" in res.stderr
