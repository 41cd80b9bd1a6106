"""Many ``autorl pretrain`` processes on one key, on SQLite and PostgreSQL (fresh databases).

* 8 processes started together: the CVAE is trained once, all print the same key, 7 reuse;
* the builder SIGKILLed mid-training: the waiter takes the lease over and finishes;
* the builder SIGSTOPped past its lease: the next call takes over and publishes; the frozen
  builder, resumed, is refused and loads the winner's artifact;
* in every case exactly one payload is in the store and every process loaded that one.

Leases are 2 s here (``AUTORL_CVAE_LEASE_SECONDS``) so takeovers happen in seconds.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import pytest
import sqlalchemy as sa

from autorl.data import make_synthetic_dataset, save_dataset
from autorl.latent._db import artifacts_table, uses_table

pytestmark = pytest.mark.slow

AUTORL = str(Path(sys.executable).with_name("autorl"))
ENV = {
    **os.environ,
    "AUTORL_CVAE_LEASE_SECONDS": "2",
    "AUTORL_CVAE_POLL_SECONDS": "0.2",
    "OMP_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}


class Proc:
    """A running ``autorl pretrain`` with its stdout/stderr in files (no pipe deadlocks)."""

    def __init__(self, args: list[str], out_dir: Path, name: str, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.out_path = out_dir / f"{name}.out"
        self.err_path = out_dir / f"{name}.err"
        self._out: IO[bytes] = open(self.out_path, "wb")  # noqa: SIM115 - closed in wait()
        self._err: IO[bytes] = open(self.err_path, "wb")  # noqa: SIM115
        self.popen = subprocess.Popen([AUTORL, *args], stdout=self._out, stderr=self._err, env={**ENV, **(env or {})})

    @property
    def pid(self) -> int:
        return self.popen.pid

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait(self, timeout: float = 240) -> int:
        rc = self.popen.wait(timeout=timeout)
        self._out.close()
        self._err.close()
        return rc

    def result(self, timeout: float = 240) -> dict[str, Any]:
        rc = self.wait(timeout)
        assert rc == 0, f"{self.name} exited {rc}: {self.stderr()[-3000:]}"
        data: dict[str, Any] = json.loads(self.out_path.read_text())
        return data

    def kill(self) -> None:
        if self.popen.poll() is None:
            with_cont = [signal.SIGCONT, signal.SIGKILL]
            for sig in with_cont:
                try:
                    os.kill(self.pid, sig)
                except ProcessLookupError:
                    break
            self.popen.wait(timeout=30)


@pytest.fixture
def procs() -> Iterator[list[Proc]]:
    started: list[Proc] = []
    yield started
    for p in started:  # never leave a stopped or running child behind
        p.kill()


@pytest.fixture
def dataset_path(tmp_path: Path) -> Path:
    path = tmp_path / "reach.h5"
    save_dataset(make_synthetic_dataset(task="FetchReachDense", n_episodes=8, seed=2), path)
    return path


def _args(dataset: Path, url: str, artifacts: Path, *extra: str) -> list[str]:
    return [
        "pretrain",
        "--dataset",
        str(dataset),
        "--storage",
        url,
        "--artifacts",
        str(artifacts),
        "--hidden-units",
        "16,16",
        "--batch-size",
        "32",
        "--json",
        *extra,
    ]


def _rows(url: str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            insp = sa.inspect(conn)
            if not insp.has_table(artifacts_table.name):
                return [], []
            rows = [dict(m) for m in conn.execute(sa.select(artifacts_table)).mappings()]
            uses = [dict(m) for m in conn.execute(sa.select(uses_table)).mappings()]
        return rows, uses
    finally:
        engine.dispose()


def _wait_for(what: str, predicate: Callable[[], bool], timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if predicate():
                return
        except sa.exc.OperationalError:
            pass  # SQLite busy while tables are being created
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _training_row(url: str) -> dict[str, Any] | None:
    rows, _ = _rows(url)
    if rows and rows[0]["status"] == "training" and (rows[0]["progress_steps"] or 0) > 0:
        return rows[0]
    return None


def test_eight_processes_train_once(db_url: str, dataset_path: Path, tmp_path: Path, procs: list[Proc]) -> None:
    artifacts = tmp_path / "artifacts"
    args = _args(dataset_path, db_url, artifacts, "--delta", "0.06", "--window", "50", "--patience", "2")
    args += ["--max-steps", "600", "--no-progress"]
    procs += [Proc([*args, "--consumer", f"worker-{i}"], tmp_path, f"p{i}") for i in range(8)]
    results = [p.result() for p in procs]

    # the property: one key, one completed training, seven reuses, one payload. How many leases
    # that took is timing (a starved builder's 2 s lease may expire and be taken over), so the
    # generation is bounded, not pinned, and the lease protocol's invariants are checked instead.
    keys = {r["key"] for r in results}
    assert len(keys) == 1, keys
    assert sorted(r["reused"] for r in results) == [False] + [True] * 7
    assert len({r["artifact_id"] for r in results}) == 1  # everyone loaded the one payload
    assert len({r["steps"] for r in results}) == 1
    rows, uses = _rows(db_url)
    assert len(rows) == 1 and rows[0]["status"] == "ready", rows
    row = rows[0]
    abandoned = row["generation"] - 1
    assert row["failures"] == abandoned  # every takeover counted the build it abandoned
    assert abandoned <= 3, f"{abandoned} builds abandoned: takeovers cascade (lease renewed too rarely?)"
    assert sum(bool(r["superseded"]) for r in results) <= abandoned  # only a lost lease supersedes a builder
    assert sorted(u["reused"] for u in uses) == [False] + [True] * 7
    assert len({u["consumer"] for u in uses}) == 8  # one use row per consumer, none double-counted
    assert [p.name for p in artifacts.iterdir()] == [results[0]["artifact_id"]]
    # seconds lost to abandoned builds: each is at most one build plus its lease running out
    winner = next(r for r in results if not r["reused"])
    slowest = max(r["call_seconds"] for r in results)
    lease = float(ENV["AUTORL_CVAE_LEASE_SECONDS"])
    assert slowest - winner["call_seconds"] <= abandoned * (winner["call_seconds"] + 2 * lease) + 60
    print(
        f"\n8 processes ({db_url.split(':')[0]}): 1 trained {winner['steps']} steps "
        f"({winner['stop_reason']}), 7 reused, {abandoned} abandoned builds; call seconds "
        f"{sorted(round(r['call_seconds'], 1) for r in results)}"
    )


def test_sigkilled_builder_is_taken_over_by_the_waiter(
    db_url: str, dataset_path: Path, tmp_path: Path, procs: list[Proc]
) -> None:
    artifacts = tmp_path / "artifacts"
    args = _args(dataset_path, db_url, artifacts, "--fixed-steps", "1500", "--progress")
    procs += [Proc([*args, "--consumer", name], tmp_path, name) for name in ("one", "two")]
    by_pid = {p.pid: p for p in procs}
    # one process trains (its row shows progress), the other waits (its stderr shows the bar)
    _wait_for("a build in progress", lambda: _training_row(db_url) is not None)
    row = _training_row(db_url)
    assert row is not None
    builder = by_pid[int(str(row["owner"]).split(":")[1])]
    waiter = next(p for p in procs if p is not builder)
    _wait_for("the waiter to be waiting", lambda: "waiting for cvae" in waiter.stderr())
    killed_at = time.monotonic()
    os.kill(builder.pid, signal.SIGKILL)
    assert builder.wait() == -signal.SIGKILL

    res = waiter.result()
    took = time.monotonic() - killed_at
    assert (res["reused"], res["generation"], res["steps"], res["stop_reason"]) == (False, 2, 1500, "fixed")
    assert "took over the build" in waiter.stderr()
    rows, uses = _rows(db_url)
    assert [(r["status"], r["generation"], r["failures"]) for r in rows] == [("ready", 2, 1)]
    assert [u["consumer"] for u in uses] == [waiter.name]  # the killed builder recorded nothing
    assert [p.name for p in artifacts.iterdir()] == [res["artifact_id"]]
    print(
        f"\nSIGKILL ({db_url.split(':')[0]}): builder killed at step ≥{row['progress_steps']}; "
        f"waiter took over (generation 2) and finished {took:.1f}s later"
    )


def test_builder_frozen_past_its_lease_is_refused(
    db_url: str, dataset_path: Path, tmp_path: Path, procs: list[Proc]
) -> None:
    artifacts = tmp_path / "artifacts"
    args = _args(dataset_path, db_url, artifacts, "--fixed-steps", "1500", "--progress")
    frozen = Proc([*args, "--consumer", "frozen"], tmp_path, "frozen")
    procs.append(frozen)
    _wait_for("the build to start", lambda: _training_row(db_url) is not None)
    os.kill(frozen.pid, signal.SIGSTOP)
    stopped_at = time.monotonic()

    nxt = Proc([*args, "--consumer", "next"], tmp_path, "next")
    procs.append(nxt)
    res = nxt.result()  # waits out the frozen lease, takes over, trains, publishes
    assert (res["reused"], res["generation"]) == (False, 2)
    assert time.monotonic() - stopped_at > 2.0  # the lease really had to run out

    os.kill(frozen.pid, signal.SIGCONT)
    late = frozen.result()
    err = frozen.stderr()
    assert "lease lost" in err or "publish refused" in err or "was taken over" in err, err[-2000:]
    # the stale builder published nothing; it loaded the winner's artifact
    assert (late["reused"], late["superseded"], late["artifact_id"]) == (True, True, res["artifact_id"])
    rows, uses = _rows(db_url)
    assert [(r["status"], r["generation"], r["failures"]) for r in rows] == [("ready", 2, 1)]
    assert sorted((u["consumer"], u["reused"]) for u in uses) == [("frozen", True), ("next", False)]
    assert [p.name for p in artifacts.iterdir()] == [res["artifact_id"]]
    how = next(m.group(0) for m in re.finditer(r"CVAE [0-9a-f]{12}: [^\n\r]*", err) if "taken over" in m.group(0))
    print(
        f"\nSIGSTOP ({db_url.split(':')[0]}): next call published generation 2; the frozen builder said: {how.strip()}"
    )
