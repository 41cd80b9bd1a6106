"""Leases and ages follow the database's clock, not a worker's (SQLite and PostgreSQL).

One worker process has a skewed clock: ``time.time`` patched ±600 s and another ``TZ``. It must

* wait for a key another process holds a live lease on (clock ahead: it would otherwise think
  the lease long expired and take the build over);
* take over a key whose lease has expired by the database's clock (clock behind: it would
  otherwise think the lease still has ten minutes to run);
* write database times into every row it creates (created, updated, ready, used).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from autorl._db import read_db_now
from autorl.data import make_synthetic_dataset
from autorl.latent import CVAEConfig, CVAERegistry, cvae_key
from autorl.latent._claims import claim
from autorl.latent._db import artifacts_table, uses_table

pytestmark = pytest.mark.slow

CHILD = r"""
import json, os, sys, time
skew = float(sys.argv[4])
_real = time.time
time.time = lambda: _real() + skew          # this process's clock is off by `skew` seconds
time.tzset()                                 # … and it lives in another time zone (TZ)
from autorl.data import make_synthetic_dataset
from autorl.errors import RegistryError
from autorl.latent import CVAEConfig, CVAERegistry
url, artifacts, mode = sys.argv[1], sys.argv[2], sys.argv[3]
ds = make_synthetic_dataset(n_episodes=4, seed=5)
out = {"skewed_time": time.time(), "real_time": _real(), "tz": time.tzname}
with CVAERegistry(url, artifacts, poll_seconds=0.1, lease_seconds=30.0) as reg:
    for seed in json.loads(mode):
        cfg = CVAEConfig(fixed_steps=8, hidden_units=(8,), batch_size=16, seed=seed)
        try:
            res = reg.get_or_train(cfg, ds, consumer=f"skewed#{seed}", progress=False, wait_timeout=3.0)
            out[str(seed)] = {"reused": res.reused, "generation": res.generation}
        except RegistryError as exc:
            out[str(seed)] = {"error": str(exc)}
print(json.dumps(out))
"""


def _cfg(seed: int) -> CVAEConfig:
    return CVAEConfig(fixed_steps=8, hidden_units=(8,), batch_size=16, seed=seed)


def _spawn(url: str, artifacts: Path, seeds: list[int], skew: float, tz: str) -> subprocess.Popen[str]:
    env = {**os.environ, "TZ": tz, "OMP_NUM_THREADS": "1"}
    args = [sys.executable, "-c", CHILD, url, str(artifacts), json.dumps(seeds), str(skew)]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _result(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err[-3000:]
    data: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return data


def _row(engine: sa.Engine, key: str) -> dict[str, Any]:
    with engine.connect() as conn:
        return dict(conn.execute(sa.select(artifacts_table).where(artifacts_table.c.key == key)).mappings().one())


def test_a_skewed_worker_follows_the_database_clock(db_url: str, tmp_path: Path) -> None:
    ds = make_synthetic_dataset(n_episodes=4, seed=5)
    artifacts = tmp_path / "artifacts"
    with CVAERegistry(db_url, artifacts) as reg:
        reg._ensure_tables()
        engine = reg._engine
        live, expired, fresh = (cvae_key(_cfg(s), ds) for s in (1, 2, 3))
        held = {"status": "training", "generation": 1, "progress_steps": 2, "failures": 0}
        # another process holds a live lease on `live` (30 s of database time) …
        assert claim(engine, {"key": live, "owner": "holder:1", **held}, lease_seconds=30)
        # … and held one on `expired` that ran out a second ago, by the database's clock
        assert claim(engine, {"key": expired, "owner": "gone:2", **held}, lease_seconds=30)
        with engine.begin() as conn:
            conn.execute(
                sa.update(artifacts_table)
                .where(artifacts_table.c.key == expired)
                .values(lease_expires=read_db_now(engine) - 1.0)
            )
        ahead = _spawn(db_url, artifacts, [1, 3], +600.0, "Asia/Tokyo")
        behind = _spawn(db_url, artifacts, [2], -600.0, "America/Los_Angeles")
        a, b = _result(ahead), _result(behind)
        assert a["skewed_time"] - a["real_time"] == pytest.approx(600, abs=1) and a["tz"][0] == "JST"

        # clock 10 minutes ahead: it waited for the live lease (and timed out), it did not take over
        assert "timed out waiting for holder:1" in a["1"]["error"]
        row = _row(engine, live)
        assert (row["status"], row["generation"], row["owner"]) == ("training", 1, "holder:1")
        # clock 10 minutes behind: the expired lease was taken over at once
        assert b["2"] == {"reused": False, "generation": 2}
        assert _row(engine, expired)["status"] == "ready"
        # the rows it wrote carry the database's time, not its own
        now = time.time()
        row = _row(engine, fresh)
        assert a["3"] == {"reused": False, "generation": 1}
        for col in ("created_at", "updated_at", "ready_at", "last_used_at", "heartbeat_at"):
            assert abs(row[col] - now) < 120, (col, row[col] - now)
        with engine.connect() as conn:
            used = conn.execute(sa.select(uses_table.c.created_at).where(uses_table.c.key == fresh)).scalar_one()
        assert abs(used - now) < 120
