"""``autorl pretrain`` and ``autorl registry …`` in-process (Minari's CliRunner habit)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from autorl.cli import app
from autorl.data import make_synthetic_dataset, save_dataset

runner = CliRunner()


@pytest.fixture
def setup(tmp_path: Path) -> tuple[list[str], list[str]]:
    ds = tmp_path / "reach.h5"
    save_dataset(make_synthetic_dataset(n_episodes=4, seed=0), ds)
    storage = ["--storage", f"sqlite:///{tmp_path}/studies.db"]
    pretrain = ["pretrain", "--dataset", str(ds), *storage, "--artifacts", str(tmp_path / "artifacts")]
    pretrain += ["--hidden-units", "8", "--batch-size", "16", "--no-progress"]
    return pretrain, storage


def test_pretrain_json_then_reuse(setup: tuple[list[str], list[str]]) -> None:
    pretrain, _ = setup
    res = runner.invoke(app, [*pretrain, "--delta", "0.5", "--window", "5", "--patience", "1", "--json"])
    assert res.exit_code == 0, res.output
    first = json.loads(res.stdout)
    assert {"key", "reused", "steps", "seconds", "stop_reason", "final_recon_loss"} <= set(first)
    assert first["reused"] is False and first["stop_reason"] in ("plateau", "max_steps")
    again = json.loads(
        runner.invoke(app, [*pretrain, "--delta", "0.5", "--window", "5", "--patience", "1", "--json"]).stdout
    )
    assert (again["key"], again["reused"], again["steps"]) == (first["key"], True, first["steps"])
    text = runner.invoke(app, [*pretrain, "--fixed-steps", "3"])
    assert text.exit_code == 0 and text.stdout.startswith("trained cvae ") and "3 steps (fixed)" in text.stdout


def test_user_mistakes_are_one_line_exit_2(setup: tuple[list[str], list[str]], tmp_path: Path) -> None:
    pretrain, _ = setup
    both = runner.invoke(app, [*pretrain, "--fixed-steps", "3", "--max-steps", "10"])
    assert both.exit_code == 2
    assert both.stderr.strip().splitlines() == [
        "error: CVAEConfig.fixed_steps: must be None when max_steps is set (fixed mode trains exactly "
        "fixed_steps updates; adaptive mode stops on a plateau or at max_steps), got 3"
    ]
    for extra, message in [
        (["--hidden-units", "a,b"], "--hidden-units: must be comma-separated integers"),
        (["--delta", "2"], "CVAEConfig.delta: must be in [0, 1), got 2.0"),
        (["--optimizer", "adagrad"], "CVAEConfig.optimizer: must be one of adam, adam_w, sgd, rmsprop, got 'adagrad'"),
    ]:
        res = runner.invoke(app, [*pretrain, *extra])
        assert res.exit_code == 2 and res.stderr.startswith(f"error: {message}"), res.output
    missing = [a if a != pretrain[2] else str(tmp_path / "nope.h5") for a in pretrain]
    res = runner.invoke(app, missing)
    assert res.exit_code == 2 and "no such dataset file" in res.stderr


def test_registry_list_show_gc_rm(
    setup: tuple[list[str], list[str]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("AUTORL_CVAE_LEASE_SECONDS", "1")  # gc's --min-age may not be shorter than the lease
    pretrain, storage = setup
    artifacts = ["--artifacts", str(tmp_path / "artifacts")]
    key = json.loads(runner.invoke(app, [*pretrain, "--fixed-steps", "3", "--consumer", "me", "--json"]).stdout)["key"]
    rows = json.loads(runner.invoke(app, ["registry", "list", *storage, "--json"]).stdout)
    assert [(r["key"], r["status"], r["uses"]) for r in rows] == [(key, "ready", 1)]
    table = runner.invoke(app, ["registry", "list", *storage])
    assert table.exit_code == 0 and key[:12] in table.stdout
    shown = json.loads(runner.invoke(app, ["registry", "show", key, *storage, "--json"]).stdout)
    assert shown["key_document"]["training"]["fixed_steps"] == 3
    assert shown["uses"][0]["consumer"] == "me"
    bad = runner.invoke(app, ["registry", "show", "../../etc/passwd", *storage])
    assert bad.exit_code == 2 and "invalid CVAE key" in bad.stderr
    time.sleep(1.2)  # older than --min-age 1
    gc = json.loads(runner.invoke(app, ["registry", "gc", *storage, *artifacts, "--min-age", "1", "--json"]).stdout)
    assert gc["unreferenced"] == []  # "me" references it
    rm = runner.invoke(app, ["registry", "rm", key, *storage, *artifacts])
    assert rm.exit_code == 0 and key in rm.stdout
    again = runner.invoke(app, ["registry", "rm", key, *storage, *artifacts])
    assert again.exit_code == 2 and "no CVAE with key" in again.stderr
    dry = runner.invoke(app, ["registry", "gc", *storage, *artifacts, "--dry-run"])
    assert dry.exit_code == 0 and dry.stdout.startswith("would remove: 0 failed")
