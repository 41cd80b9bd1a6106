"""The compute ledger (autorl.study._ledger): the coupled-equivalent estimate and old tables."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from autorl.study import Ledger, TrialCompute, compute_report


def _row(**changes: Any) -> TrialCompute:
    base: dict[str, Any] = {
        "study_name": "s",
        "trial_number": 0,
        "state": "complete",
        "cvae_key": "k" * 64,
        "subset_key": None,
        "cvae_reused": True,
        "cvae_steps": 0,
        "cvae_seconds": 0.0,
        "cvae_seconds_saved": 20.0,
        "artifact_steps": 4000,
        "artifact_seconds": 20.0,  # 5 ms per CVAE step
        "distill_seconds": 0.0,
        "policy_steps": 1000,
        "policy_seconds": 4.0,  # a batched share
        "eval_seconds": 1.0,
        "planned_policy_steps": 5000,
        "reference_policy_seconds": 10.0,  # 1000 steps at stock PLAS's 10 ms
    }
    return TrialCompute(**{**base, **changes})


def test_coupled_equivalent_prices_the_whole_planned_warmup_and_single_trial_policy_steps() -> None:
    """A trial pruned after 1,000 of 5,000 steps would have paid stock PLAS's full 5,000-step warm-up."""
    row = _row()
    assert row.coupled_equivalent_seconds == pytest.approx(5000 * 0.005 + 10.0 + 1.0)
    # rows from before the new columns: priced as before (executed steps, own policy seconds)
    old = _row(planned_policy_steps=None, reference_policy_seconds=None)
    assert old.coupled_equivalent_seconds == pytest.approx(1000 * 0.005 + 4.0 + 1.0)
    # a coupled study's own row is its actual cost
    coupled = _row(cvae_key="coupled", cvae_reused=False, cvae_steps=5000, cvae_seconds=25.0, cvae_seconds_saved=0.0)
    assert coupled.coupled_equivalent_seconds == pytest.approx(coupled.actual_seconds) == pytest.approx(30.0)


def test_a_ledger_table_from_before_the_new_columns_gets_them(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'old.db'}"
    engine = sa.create_engine(url)
    with engine.begin() as conn:  # the table as the previous release created it
        conn.execute(
            sa.text(
                "CREATE TABLE autorl_trial_compute (id INTEGER PRIMARY KEY, study_name VARCHAR(512) NOT NULL, "
                "trial_number INTEGER NOT NULL, state VARCHAR(16) NOT NULL, cvae_key VARCHAR(64) NOT NULL, "
                "subset_key VARCHAR(64), cvae_reused BOOLEAN NOT NULL, cvae_steps INTEGER NOT NULL, "
                "cvae_seconds FLOAT NOT NULL, cvae_seconds_saved FLOAT NOT NULL, artifact_steps INTEGER NOT NULL, "
                "artifact_seconds FLOAT NOT NULL, distill_seconds FLOAT NOT NULL, policy_steps INTEGER NOT NULL, "
                "policy_seconds FLOAT NOT NULL, eval_seconds FLOAT NOT NULL, recorded_at FLOAT NOT NULL, "
                "CONSTRAINT uq_autorl_trial_compute UNIQUE (study_name, trial_number))"
            )
        )
        conn.execute(
            sa.text(
                "INSERT INTO autorl_trial_compute VALUES (1, 's', 0, 'complete', 'k', NULL, 1, 0, 0, 20, 4000, 20, "
                "0, 1000, 4, 1, 0)"
            )
        )
    engine.dispose()
    ledger = Ledger(url)
    ledger.record(_row(trial_number=1))
    ledger.dispose()
    Ledger(url).dispose()  # opening it again finds the columns there
    rows = compute_report(url, "s").trials
    assert [(r.trial_number, r.planned_policy_steps, r.reference_policy_seconds) for r in rows] == [
        (0, None, None),
        (1, 5000, 10.0),
    ]
    assert rows[0].coupled_equivalent_seconds == pytest.approx(10.0)
