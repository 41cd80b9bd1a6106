"""Faults below the registry: the database server crashes, a SQLite writer dies holding the lock.

* PostgreSQL (a private cluster): ``kill -9`` of the postmaster while one ``autorl pretrain``
  builds and another waits, then a restart: the build is finished (or taken over), both
  processes get the one artifact, nothing is lost or half-written;
* SQLite: a process SIGKILLed inside a ``BEGIN IMMEDIATE`` transaction (holding the write
  lock, with uncommitted changes): the others, blocked on the lock, continue as soon as the OS
  releases it; the uncommitted changes are gone and the file passes ``integrity_check``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from autorl.data import make_synthetic_dataset, save_dataset
from autorl.latent import CVAEConfig, CVAERegistry
from autorl.latent._db import artifacts_table, uses_table
from autorl.testing import PrivateCluster
from tests.latent.test_multiprocess import Proc, _args, _rows, _training_row, _wait_for

pytestmark = pytest.mark.slow


@pytest.mark.postgres
def test_postmaster_killed_mid_build_then_restarted(private_postgres: PrivateCluster, tmp_path: Path) -> None:
    url = private_postgres.create_database("faults")
    dataset = tmp_path / "reach.h5"
    save_dataset(make_synthetic_dataset(task="FetchReachDense", n_episodes=8, seed=2), dataset)
    artifacts = tmp_path / "artifacts"
    env = {"AUTORL_CVAE_LEASE_SECONDS": "10", "AUTORL_CVAE_POLL_SECONDS": "0.2"}
    args = _args(dataset, url, artifacts, "--fixed-steps", "4000", "--progress")
    procs = [Proc([*args, "--consumer", name], tmp_path, name, env=env) for name in ("one", "two")]
    try:
        _wait_for("a build in progress", lambda: _training_row(url) is not None)
        row = _training_row(url)
        assert row is not None
        builder = next(p for p in procs if p.pid == int(str(row["owner"]).split(":")[1]))
        waiter = next(p for p in procs if p is not builder)
        _wait_for("the waiter to be waiting", lambda: "waiting for cvae" in waiter.stderr())
        t0 = time.monotonic()
        private_postgres.kill9()
        down = time.monotonic() - t0
        time.sleep(1.0)  # the server stays down a moment
        private_postgres.start()
        outage = time.monotonic() - t0
        results = {p.name: p.result() for p in procs}
    finally:
        for p in procs:
            p.kill()
    first, second = results["one"], results["two"]
    assert first["key"] == second["key"] and first["artifact_id"] == second["artifact_id"]
    assert sorted([first["reused"], second["reused"]]) == [False, True]
    assert first["steps"] == second["steps"] == 4000
    rows, uses = _rows(url)
    assert [(r["status"], r["artifact_id"]) for r in rows] == [("ready", first["artifact_id"])]
    assert sorted(u["consumer"] for u in uses) == ["one", "two"]
    assert [p.name for p in artifacts.iterdir()] == [first["artifact_id"]]  # one payload, no half-written one
    with CVAERegistry(url, artifacts) as reg:  # the payload verifies against its recorded sha256
        assert reg.load(first["key"]).steps == 4000
    generation = rows[0]["generation"]
    print(
        f"\nkill -9 postmaster mid-build: down {down:.1f}s + 1s, back after {outage:.1f}s; "
        f"build {'finished by its builder' if generation == 1 else 'taken over'} (generation {generation})"
    )


HOLDER = r"""
import sqlite3, sys, time
conn = sqlite3.connect(sys.argv[1], isolation_level=None, timeout=60)
conn.execute("BEGIN IMMEDIATE")                      # the write lock, held
conn.execute("UPDATE autorl_cvae_artifacts SET status = 'failed', artifact_id = 'garbage'")
conn.execute("DELETE FROM autorl_cvae_uses")
print("locked", flush=True)
time.sleep(600)                                      # … until SIGKILLed
"""


def test_sqlite_writer_killed_holding_the_lock(tmp_path: Path) -> None:
    db = tmp_path / "registry.db"
    url = f"sqlite:///{db}"
    ds = make_synthetic_dataset(n_episodes=4, seed=5)
    cfg = [CVAEConfig(fixed_steps=8, hidden_units=(8,), batch_size=16, seed=s) for s in (1, 2)]
    artifacts = tmp_path / "artifacts"
    with CVAERegistry(url, artifacts) as reg:
        built = reg.get_or_train(cfg[0], ds, consumer="before#0", progress=False)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(db)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        out: dict[str, Any] = {}

        def work(name: str, config: CVAEConfig) -> None:
            try:
                with CVAERegistry(url, artifacts, poll_seconds=0.05) as r:
                    out[name] = r.get_or_train(config, ds, consumer=f"{name}#1", progress=False)
            except BaseException as exc:
                out[name] = exc

        threads = [
            threading.Thread(target=work, args=("reuse", cfg[0])),
            threading.Thread(target=work, args=("build", cfg[1])),
        ]
        for t in threads:
            t.start()
        time.sleep(1.5)
        assert out == {}, out  # both blocked on the lock (busy timeout 60 s)
        killed = time.monotonic()
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(10)
        for t in threads:
            t.join(60)
        took = time.monotonic() - killed
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait(10)
    assert not isinstance(out["reuse"], BaseException) and not isinstance(out["build"], BaseException), out
    assert (out["reuse"].reused, out["reuse"].artifact_id) == (True, built.artifact_id)
    assert out["build"].reused is False
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            assert conn.execute(sa.text("PRAGMA integrity_check")).scalar() == "ok"
            rows = {r.key: r for r in conn.execute(sa.select(artifacts_table))}
            consumers = sorted(r.consumer for r in conn.execute(sa.select(uses_table)))
    finally:
        engine.dispose()
    # the killed writer's uncommitted UPDATE/DELETE never happened
    assert {(r.status, r.artifact_id) for r in rows.values()} == {
        ("ready", built.artifact_id),
        ("ready", out["build"].artifact_id),
    }
    assert consumers == ["before#0", "build#1", "reuse#1"]
    with CVAERegistry(url, artifacts) as reg:
        assert reg.load(built.key).key == built.key
    print(f"\nSQLite writer SIGKILLed holding the lock: both waiters done {took:.1f}s later, integrity ok")
