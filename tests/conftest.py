"""Shared fixtures: every test gets its own temp roots; tiny synthetic datasets; tiny study specs.

The study specs (on a real, small scripted FetchReach dataset) are here, not in tests/study/,
because tests/study/ and tests/cli/ (``autorl compute`` / ``report``) both use them.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from autorl.data import OfflineDataset, collect_dataset, make_synthetic_dataset, save_dataset, scripted_behaviours
from autorl.study import StudySpec, parse_spec
from autorl.testing import PrivateCluster, postgres_bindir

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _isolated_roots(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Point every default storage root at a temp dir (Minari's conftest habit)."""
    monkeypatch.setenv("AUTORL_HOME", str(tmp_path / "autorl-home"))
    # Minari's local storage, beside the test's root (not in it: bad-input tests snapshot the root)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path.parent / f"{tmp_path.name}-minari"))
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


# -- a private PostgreSQL cluster (fault tests: restart it, kill -9 it): autorl.testing.PrivateCluster


@pytest.fixture
def private_postgres() -> Iterator[PrivateCluster]:
    """A started :class:`PrivateCluster`, always stopped and removed afterwards.

    Skips (with the reason) when the PostgreSQL server binaries are missing or cannot be run;
    fails instead under ``AUTORL_REQUIRE_POSTGRES=1``.
    """
    bindir = postgres_bindir()
    reason = (
        None if bindir is not None else "PostgreSQL server binaries (initdb, pg_ctl) not found; set AUTORL_PG_BINDIR"
    )
    cluster: PrivateCluster | None = None
    if bindir is not None:
        try:
            cluster = PrivateCluster(bindir)
            cluster.start()
        except Exception as exc:  # e.g. no postgres user, no permission
            reason = f"cannot run a private PostgreSQL cluster from {bindir} ({str(exc).splitlines()[0]})"
            if cluster is not None:
                cluster.destroy()
                cluster = None
    if cluster is None:
        assert reason is not None
        if os.environ.get("AUTORL_REQUIRE_POSTGRES") == "1":
            pytest.fail(reason + "; AUTORL_REQUIRE_POSTGRES=1 makes this a failure")
        pytest.skip(reason)
    try:
        yield cluster
    finally:
        cluster.destroy()


# -- tiny study specs (tests/study, tests/cli) -------------------------------------------------
@pytest.fixture(scope="session")
def reach_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "reach.h5"
    ds = collect_dataset(
        task="FetchReachDense",
        behaviours=scripted_behaviours("FetchReachDense"),
        n_episodes=40,
        seed=0,
        behaviour_policy="scripted",
        workers=1,
        progress=False,
    )
    save_dataset(ds, path)
    return path


def tiny_spec_data(root: Path, dataset: Path, **overrides: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "name": "tiny",
        "task": "FetchReachDense",
        "seed": 0,
        "dataset": {"path": str(dataset)},
        "distill": {"k": 20},
        "latent": {
            "delta": {"type": "categorical", "choices": [0.05, 0.5]},
            "window": 10,
            "patience": 1,
            "alpha": 0.5,
            "max_steps": 60,
            "hidden_units": [32, 32],
        },
        "policy": {
            "actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True},
            "batch_size": 32,
            "actor_hidden_size": 32,
            "critic_hidden_size": 32,
        },
        "budget": {"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 3},
        "evaluation": {"test_top_k": 3},  # ≤ n_trials (a spec rule)
        "sampler": {"name": "RandomSampler"},
        "pruner": {"name": "NopPruner"},
        "storage": {
            "url": f"sqlite:///{root / 'study.db'}",
            "artifacts": str(root / "artifacts"),
            "heartbeat_interval": 1,
            "grace_period": 4,
        },
    }
    data.update(overrides)
    return data


@pytest.fixture
def tiny_spec(tmp_path: Path, reach_h5: Path) -> StudySpec:
    return parse_spec(tiny_spec_data(tmp_path, reach_h5))


@pytest.fixture
def spec_data(tmp_path: Path, reach_h5: Path) -> Any:
    """``spec_data(**overrides)`` → tiny spec data rooted in this test's tmp dir."""

    def make(**overrides: Any) -> dict[str, Any]:
        return tiny_spec_data(tmp_path, reach_h5, **overrides)

    return make


@pytest.fixture(autouse=True)
def _close_db_pools() -> Iterator[None]:
    """Each test's pooled server connections are closed after it (autorl._db keeps one pool per URL
    and process for the process's life; a test's database is dropped at its end)."""
    yield
    from autorl._db import close_pools

    close_pools()
