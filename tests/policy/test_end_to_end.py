"""End to end on real (small) Fetch data through the CLI: collect → pretrain → train → evaluate."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from autorl.cli import app

runner = CliRunner()


def _run(*args: str) -> dict:  # type: ignore[type-arg]
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)  # type: ignore[no-any-return]


@pytest.mark.slow
def test_scripted_reach_decoupled_and_coupled(tmp_path: Path) -> None:
    data = tmp_path / "reach.h5"
    storage, artifacts = f"sqlite:///{tmp_path / 'db.sqlite'}", str(tmp_path / "artifacts")
    evaluation = ["--seeds", "2", "--episodes", "2"]
    _run("collect", "--task", "FetchReachDense", "--episodes", "40", "--out", str(data), "--workers", "1")
    key = _run(
        "pretrain", "--dataset", str(data), "--storage", storage, "--artifacts", artifacts, "--fixed-steps", "300",
        "--no-progress",
    )["key"]  # fmt: skip
    dec = _run(
        "train", "--dataset", str(data), "--cvae", key, "--storage", storage, "--artifacts", artifacts,
        "--steps", "200", "--eval-every", "100", "--out", str(tmp_path / "dec"), *evaluation,
    )  # fmt: skip
    assert dec["mode"] == "decoupled" and dec["cvae_key"] == key and dec["steps"] == 200
    assert [e["policy_step"] for e in dec["evaluations"]] == [100, 200]
    cou = _run(
        "train", "--dataset", str(data), "--coupled", "--steps", "200", "--eval-every", "100",
        "--out", str(tmp_path / "cou"), *evaluation,
    )  # fmt: skip
    assert (cou["warmup_steps"], cou["policy_steps"]) == (100, 100)
    for doc in (dec, cou):
        again = _run("evaluate", doc["checkpoint"], "--task", "FetchReachDense", *evaluation)
        assert again["episode_rewards"] == doc["final_eval"]["episode_rewards"]
