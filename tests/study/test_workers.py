"""Several workers on one study (SQLite and PostgreSQL), and a worker killed mid-trial."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import optuna
import pytest
import sqlalchemy as sa
import yaml
from optuna.trial import TrialState

from autorl._optuna_compat import open_optuna_storage
from autorl.study import compute_report, parse_spec, run_study

pytestmark = pytest.mark.slow


def _check_study(url: str, name: str, expected: int) -> None:
    study = optuna.load_study(study_name=name, storage=url)
    trials = study.get_trials()
    numbers = [t.number for t in trials]
    assert numbers == list(range(len(trials))), "trial numbers are contiguous and unique"
    assert not [t for t in trials if t.state == TrialState.RUNNING], "nothing left RUNNING"
    done = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert expected <= len(done) <= expected + 3  # workers finishing their last trial may overshoot
    report = compute_report(url, name)
    assert sorted(r.trial_number for r in report.trials) == sorted(t.number for t in done)
    keys = {t.user_attrs["cvae_key"] for t in done}
    assert report.totals["cvae_trainings"] == len(keys), "each latent key trained exactly once"
    assert report.totals["cvae_reuses"] == len(done) - len(keys)
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(sa.text("SELECT key, status FROM autorl_cvae_artifacts")).all()
    engine.dispose()
    assert {k for k, s in rows if s == "ready"} == keys


def _four_workers(spec_data: Any, url: str) -> None:
    spec = parse_spec(
        spec_data(
            storage={"url": url, "artifacts": spec_data()["storage"]["artifacts"]},
            budget={"policy_steps": 10, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 8},
        )
    )
    run_study(spec, workers=4, progress=False)
    _check_study(url, spec.name, 8)


def test_four_workers_sqlite(spec_data: Any, tmp_path: Path) -> None:
    _four_workers(spec_data, f"sqlite:///{tmp_path / 'w.db'}")


@pytest.mark.postgres
def test_four_workers_postgres(spec_data: Any, postgres_url: str) -> None:
    _four_workers(spec_data, postgres_url)


def test_killed_worker_trial_fails_and_is_retried(spec_data: Any, tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'k.db'}"
    data = spec_data(
        storage={"url": url, "artifacts": str(tmp_path / "artifacts"), "heartbeat_interval": 1, "grace_period": 3},
        budget={"policy_steps": 300, "eval_every": 100, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 3},
        latent={"window": 10, "patience": 1, "max_steps": 30, "hidden_units": [32, 32]},
    )
    spec_path = tmp_path / "spec.yaml"
    spec_path.write_text(yaml.safe_dump(data))
    spec = parse_spec(data)
    # create the study once, as `autorl optimize` does, then start two independent workers
    optuna.create_study(
        study_name=spec.name, storage=open_optuna_storage(url, heartbeat=spec.storage.heartbeat), direction="maximize"
    )
    cmd = [sys.executable, "-m", "autorl.cli", "worker", str(spec_path), "--storage", url]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    victim = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    study = optuna.load_study(study_name=spec.name, storage=url)
    while time.monotonic() < deadline:  # wait until its trial is well into policy training
        running = study.get_trials(states=(TrialState.RUNNING,))
        if running and "cvae_key" in running[0].user_attrs:
            break
        time.sleep(0.5)
    else:
        victim.kill()
        pytest.fail("the first worker never started a trial")
    time.sleep(1.0)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    killed = running[0].number
    survivor = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert survivor.returncode == 0, survivor.stderr[-2000:]
    trials = optuna.load_study(study_name=spec.name, storage=url).get_trials()
    assert trials[killed].state == TrialState.FAIL
    retried = [t for t in trials if optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number(t) == killed]
    assert retried and retried[0].state in (TrialState.COMPLETE, TrialState.PRUNED)
    assert not [t for t in trials if t.state == TrialState.RUNNING]


def test_parallel_workers_on_a_seeded_sampler_never_draw_the_same_params(spec_data: Any, tmp_path: Path) -> None:
    """``sampler.kwargs.seed`` used to seed every worker alike: trials 0, 1, 2 had identical params."""
    url = f"sqlite:///{tmp_path / 'seeded.db'}"
    spec = parse_spec(
        spec_data(
            storage={"url": url, "artifacts": str(tmp_path / "artifacts")},
            sampler={"name": "TPESampler", "kwargs": {"seed": 0}},
            budget={"policy_steps": 10, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 6},
        )
    )
    study = run_study(spec, workers=3, progress=False)
    drawn = [tuple(sorted(t.params.items())) for t in study.trials]
    assert len(drawn) >= 6
    assert len(set(drawn)) == len(drawn), drawn
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        numbers = [r[0] for r in conn.execute(sa.text("SELECT worker FROM autorl_study_workers ORDER BY worker"))]
    engine.dispose()
    assert numbers == [1, 2, 3]
