"""``autorl optimize studies/quickstart.yaml`` end to end on a fresh directory, then the dashboard opens it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState
from typer.testing import CliRunner

from autorl.cli import app

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def test_quickstart_end_to_end(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "studies").mkdir()
    shutil.copy(ROOT / "studies" / "quickstart.yaml", tmp_path / "studies" / "quickstart.yaml")
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["optimize", "studies/quickstart.yaml", "--json"])
    assert res.exit_code == 0, res.output[-3000:]
    summary = json.loads(res.stdout[res.stdout.index("{") :])
    assert summary["n_complete"] + summary["n_pruned"] >= 8
    assert summary["n_failed"] == 0
    compute = summary["compute"]
    assert compute["distinct_cvae_keys"] >= 2
    assert compute["cvae_trainings"] == compute["distinct_cvae_keys"]
    assert compute["cvae_reuses"] == compute["n_trials"] - compute["cvae_trainings"]
    assert compute["cvae_seconds_saved"] > 0
    db = tmp_path / "studies" / "quickstart.db"
    assert db.exists()
    study = optuna.load_study(study_name="quickstart", storage=f"sqlite:///{db}")
    assert not study.get_trials(states=(TrialState.RUNNING,))
    # optuna-dashboard's own app reads the file
    import optuna_dashboard

    assert optuna_dashboard.wsgi(f"sqlite:///{db}") is not None
    # rerunning resumes: nothing new runs
    res = CliRunner().invoke(app, ["optimize", "studies/quickstart.yaml", "--json"])
    assert res.exit_code == 0
    assert len(optuna.load_study(study_name="quickstart", storage=f"sqlite:///{db}").trials) == len(study.trials)
