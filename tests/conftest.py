"""Shared fixtures: every test gets its own temp roots; tiny synthetic datasets."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from autorl.data import OfflineDataset, make_synthetic_dataset

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _isolated_roots(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Point every default storage root at a temp dir (Minari's conftest habit)."""
    monkeypatch.setenv("AUTORL_HOME", str(tmp_path / "autorl-home"))
    monkeypatch.chdir(tmp_path)


@pytest.fixture
def reach_dataset() -> OfflineDataset:
    return make_synthetic_dataset(task="FetchReachDense", n_episodes=8, seed=0)


@pytest.fixture
def push_dataset() -> OfflineDataset:
    return make_synthetic_dataset(task="FetchPushDense", n_episodes=8, seed=1)


def _postgres_reachable(url: str) -> str | None:
    """None when ``url`` accepts connections, else the reason."""
    import sqlalchemy as sa

    try:
        engine = sa.create_engine(url, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
        engine.dispose()
    except Exception as exc:
        return f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
    return None


@pytest.fixture
def postgres_url() -> str:
    """A fresh, empty PostgreSQL database for this test (dropped afterwards).

    Skips when no server answers on 127.0.0.1:5432 (a newcomer's laptop); fails instead when
    ``AUTORL_REQUIRE_POSTGRES=1`` (set by ``.ci/run``), so CI always runs these tests.
    """
    import uuid

    import sqlalchemy as sa

    admin = os.environ.get("AUTORL_POSTGRES_ADMIN_URL", "postgresql+psycopg2://postgres@127.0.0.1:5432/postgres")
    reason = _postgres_reachable(admin)
    if reason is not None:
        msg = f"PostgreSQL not reachable at {admin} ({reason})"
        if os.environ.get("AUTORL_REQUIRE_POSTGRES") == "1":
            pytest.fail(msg + "; AUTORL_REQUIRE_POSTGRES=1 makes this a failure")
        pytest.skip(msg)
    name = f"autorl_test_{uuid.uuid4().hex[:12]}"
    engine = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = admin.rsplit("/", 1)[0] + f"/{name}"
    yield url  # type: ignore[misc]
    with engine.connect() as conn:
        conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    engine.dispose()
