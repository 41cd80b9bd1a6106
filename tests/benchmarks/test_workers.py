"""benchmarks/workers.py at a tiny size, in every PostgreSQL mode: its verdict, the connection budget, and a verdict that can fail."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _bench() -> Any:
    spec = importlib.util.spec_from_file_location("bench_workers", ROOT / "benchmarks" / "workers.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(**changes: Any) -> dict[str, Any]:
    good = {
        "exit code": 0, "lost": 0, "duplicated": 0, "running left": 0, "failed trials": 0, "tracebacks": 0,
        "storage error lines": 0, "numbers contiguous": True, "complete+pruned": 10, "target": 10,
        "trainings per key": "1,1", "cvae keys": 2,
    }  # fmt: skip
    return {**good, **changes}


@pytest.mark.parametrize(
    "bad",
    [{"failed trials": 12}, {"tracebacks": 72}, {"storage error lines": 3}, {"exit code": 1}, {"lost": 1},
     {"trainings per key": "1,2"}, {"complete+pruned": 9}],
)  # fmt: skip
def test_the_verdict_fails_on_failed_trials_tracebacks_and_storage_errors(bad: dict[str, Any]) -> None:
    ok = _bench()._ok
    assert ok(_row())
    assert not ok(_row(**bad))  # the 26-worker run of issue 28 (12 FAILED, 72 tracebacks) printed OK before


def _pgbouncer() -> str | None:
    return shutil.which("pgbouncer") or ("/usr/sbin/pgbouncer" if Path("/usr/sbin/pgbouncer").exists() else None)


@pytest.mark.slow
@pytest.mark.postgres
def test_every_mode_carries_a_small_study_within_the_connection_budget(postgres_url: str) -> None:
    modes = ["direct", "proxy", "pgbouncer"]
    if _pgbouncer() is None:
        reason = "pgbouncer not installed (Debian: apt-get install pgbouncer; .ci/run installs it)"
        if os.environ.get("AUTORL_REQUIRE_POSTGRES") == "1":
            pytest.fail(reason + "; AUTORL_REQUIRE_POSTGRES=1 makes this a failure")
        modes.remove("pgbouncer")  # the other two still run; the skip is said at the end
    admin = postgres_url.rsplit("/", 1)[0] + "/postgres"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "workers.py"), "--pg-workers", "3", "--trials", "6"]
    cmd += ["--skip-sqlite", "--modes", ",".join(modes), "--pg-admin", admin, "--episodes", "10"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    rows = [re.split(r"\s{2,}", line.strip()) for line in res.stdout.splitlines() if "  " in line]
    table = {row[0]: row[1:] for row in rows}
    assert table["mode"] == modes
    for i, mode in enumerate(modes):
        assert table["verdict"][i] == "OK" and table["failed trials"][i] == "0" and table["tracebacks"][i] == "0"
        if mode != "pgbouncer":  # through PgBouncer the server's connections are PgBouncer's
            assert 1 <= int(table["peak per process"][i]) <= 2, res.stdout  # the budget, in pg_stat_activity
        else:
            assert int(table["peak connections (db)"][i]) <= 20  # PgBouncer's pool, not its clients'
    if "pgbouncer" not in modes:
        pytest.skip("pgbouncer not installed: direct and proxy passed, PgBouncer's mode was not run")
