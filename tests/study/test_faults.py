"""A PostgreSQL restart in the middle of a 2-worker study loses neither a trial nor a CVAE.

The study runs on a private cluster (``private_postgres``); a thread restarts it as soon as both
workers have a trial RUNNING: a fast shutdown (every session is terminated), 3 s down
(connections refused: heartbeats, reports, registry statements all fail meanwhile), start. Every storage call of a running trial retries the blip
(``autorl._optuna_compat.RetryingRDBStorage``, its heartbeat included), the registry retries its own
statements, and our engines retry reconnecting, so the study finishes with every trial
COMPLETE or PRUNED (none FAILed by the blip, none FAILed as stale while alive) and each CVAE
key trained exactly once.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import optuna
import pytest
import sqlalchemy as sa
from optuna.trial import TrialState

from autorl.study import compute_report, parse_spec, run_study
from autorl.testing import PrivateCluster

pytestmark = [pytest.mark.slow, pytest.mark.postgres]


class Restarter(threading.Thread):
    """Restarts the cluster, down for ``down`` seconds, once ``want`` trials are RUNNING (or any,
    after ``patience`` seconds)."""

    def __init__(
        self, cluster: PrivateCluster, url: str, *, want: int = 2, patience: float = 60.0, down: float = 3.0
    ) -> None:
        super().__init__(daemon=True)
        self.cluster, self.url, self.want, self.patience, self.down = cluster, url, want, patience, down
        self.done = threading.Event()
        self.info: dict[str, Any] = {}

    def _running(self, engine: sa.Engine) -> int:
        try:
            with engine.connect() as conn:
                return int(conn.execute(sa.text("SELECT count(*) FROM trials WHERE state = 'RUNNING'")).scalar() or 0)
        except sa.exc.SQLAlchemyError:
            return 0  # tables not there yet

    def run(self) -> None:
        engine = sa.create_engine(self.url, pool_pre_ping=True)
        t0 = time.monotonic()
        try:
            while not self.done.is_set():
                n = self._running(engine)
                if n >= self.want or (n >= 1 and time.monotonic() - t0 > self.patience):
                    engine.dispose()
                    started = time.monotonic()
                    self.cluster.stop()
                    time.sleep(self.down)
                    self.cluster.start()
                    self.info = {"running": n, "outage": time.monotonic() - started, "at": started - t0}
                    return
                time.sleep(0.2)
        except Exception as exc:  # reported by the test
            self.info = {"error": repr(exc)}
        finally:
            engine.dispose()


def test_a_database_restart_mid_study_loses_nothing(
    private_postgres: PrivateCluster, spec_data: Any, tmp_path: Any
) -> None:
    url = private_postgres.create_database("study")
    spec = parse_spec(
        spec_data(
            storage={
                "url": url,
                "artifacts": str(tmp_path / "artifacts"),
                "heartbeat_interval": 1,
                "grace_period": 10,
            },
            budget={"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 6},
        )
    )
    restarter = Restarter(private_postgres, url)
    restarter.start()
    t0 = time.monotonic()
    try:
        run_study(spec, workers=2, progress=False)
    finally:
        restarter.done.set()
        restarter.join(60)
    wall = time.monotonic() - t0
    assert "running" in restarter.info, f"the cluster was never restarted: {restarter.info}"

    trials = optuna.load_study(study_name=spec.name, storage=url).get_trials()
    states = {t.number: t.state.name for t in trials}
    assert all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials), states
    assert len(trials) >= 6
    keys = {t.user_attrs["cvae_key"] for t in trials}
    report = compute_report(url, spec.name)
    assert sorted(r.trial_number for r in report.trials) == sorted(states)
    assert report.totals["cvae_trainings"] == len(keys), "each latent key trained exactly once"
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(sa.text("SELECT key, status, generation, failures FROM autorl_cvae_artifacts")).all()
            trained = conn.execute(
                sa.text("SELECT key, count(*) FROM autorl_cvae_uses WHERE NOT reused GROUP BY key")
            ).all()
    finally:
        engine.dispose()
    assert {(k, s, g, f) for k, s, g, f in rows} == {(k, "ready", 1, 0) for k in keys}
    assert dict(trained) == dict.fromkeys(keys, 1)
    print(
        f"\nrestart after {restarter.info['at']:.1f}s with {restarter.info['running']} trial(s) running, "
        f"down {restarter.info['outage']:.1f}s; {len(trials)} trials {sorted(set(states.values()))}, "
        f"{len(keys)} CVAE key(s) trained once; study {wall:.0f}s"
    )
