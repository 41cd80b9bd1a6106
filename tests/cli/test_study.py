"""``autorl optimize`` / ``compute`` / ``report`` in-process via Typer's CliRunner.

A rejected spec touches no database; the ledger and the HTML report of a tiny real study.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from autorl.cli import app
from autorl.study import StudySpec, run_study

BASE: dict[str, Any] = {"name": "t", "task": "FetchReachDense"}


def _with(**sections: Any) -> dict[str, Any]:
    """A study spec's data (as in tests/study/test_spec.py)."""
    return {**BASE, **sections}


def test_unknown_sampler_and_pruner_rejected_before_any_database(tmp_path: Path) -> None:
    for section, expected in (("sampler", "sampler.name: unknown Optuna sampler"), ("pruner", "pruner.name: unknown")):
        spec = tmp_path / f"{section}.yaml"
        db = tmp_path / f"{section}.db"
        spec.write_text(yaml.safe_dump(_with(**{section: {"name": "Nope"}}, storage={"url": f"sqlite:///{db}"})))
        res = CliRunner().invoke(app, ["optimize", str(spec)])
        assert res.exit_code == 2, res.output
        assert expected in res.stderr
        assert not db.exists()


def test_cli_spec_error_exits_2_and_writes_nothing(tmp_path: Path) -> None:
    db = tmp_path / "x.db"
    spec = tmp_path / "bad.yaml"
    spec.write_text(yaml.safe_dump(_with(latent={"delta": 3.0}, storage={"url": f"sqlite:///{db}"})))
    res = CliRunner().invoke(app, ["optimize", str(spec)])
    assert res.exit_code == 2
    assert res.stderr.strip() == f"error: {spec}: latent.delta: must be in [0, 1), got 3.0"
    assert not db.exists()
    assert not (tmp_path / "studies").exists()


def test_cli_compute_json(tiny_spec: StudySpec, tmp_path: Path) -> None:
    run_study(tiny_spec, n_trials=2, progress=False)
    res = CliRunner().invoke(app, ["compute", "tiny", "--storage", tiny_spec.storage_url, "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    for key in (
        "cvae_trainings",
        "cvae_reuses",
        "cvae_seconds_trained",
        "cvae_seconds_saved",
        "coupled_equivalent_seconds",
        "actual_seconds",
        "trials",
    ):
        assert key in data
    assert len(data["trials"]) == 2
    assert all("cvae_key" in t for t in data["trials"])
    out = tmp_path / "report.html"
    res = CliRunner().invoke(
        app,
        [
            "report",
            "tiny",
            "--out",
            str(out),
            "--storage",
            tiny_spec.storage_url,
            "--artifacts",
            str(tiny_spec.artifacts_dir),
        ],
    )
    assert res.exit_code == 0, res.output
    html = out.read_text()
    assert "Optimisation history" in html and "Compute saved" in html and "CVAE loss curves" in html


def test_cli_compute_unknown_study(tiny_spec: StudySpec) -> None:
    res = CliRunner().invoke(app, ["compute", "nope", "--storage", tiny_spec.storage_url])
    assert res.exit_code == 2
    assert "no ledger rows" in res.stderr


@pytest.mark.slow
def test_a_clean_run_leaves_no_sqlite_wal_or_shm_files(spec_data: Any, tmp_path: Path) -> None:
    """WAL mode keeps ``-wal``/``-shm`` beside the database while a connection is open; a finished
    ``autorl optimize`` (its own process, as a user runs it) must close every engine it opened."""
    import subprocess
    import sys

    import yaml

    data = spec_data(
        budget={"policy_steps": 10, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 2},
        evaluation={"test_top_k": 2},
    )
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(data))
    done = subprocess.run(
        [sys.executable, "-m", "autorl.cli", "optimize", str(path), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    db = Path(data["storage"]["url"].removeprefix("sqlite:///"))
    assert db.is_file()
    leftovers = sorted(p.name for p in db.parent.iterdir() if p.name.endswith(("-wal", "-shm", "-journal")))
    assert leftovers == []
