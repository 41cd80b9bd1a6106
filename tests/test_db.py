"""autorl._db: URL checks, engine settings, retries, race-safe inserts, the Optuna storage factory."""

from __future__ import annotations

import types
import warnings
from pathlib import Path

import optuna
import pytest
import sqlalchemy as sa

import autorl._db as db
from autorl._db import (
    HeartbeatSettings,
    check_url,
    create_engine,
    engine_kwargs_for,
    insert_ignore,
    open_optuna_storage,
    retrying,
    root_cause,
)
from autorl._optuna_compat import rdb_engine
from autorl.errors import ConfigError, RegistryError


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def any_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A fresh database of each kind."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path}/db.sqlite"
    url: str = request.getfixturevalue("postgres_url")
    return url


@pytest.fixture
def no_sleep(monkeypatch: pytest.MonkeyPatch) -> None:
    """Retries back off with time.sleep; tests of giving up need not wait."""
    monkeypatch.setattr(db, "time", types.SimpleNamespace(sleep=lambda _s: None))


# -- URL check and engines --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("not a url", "is not a SQLAlchemy URL"),
        ("sqlite://", "in-memory SQLite"),
        ("sqlite:///:memory:", "in-memory SQLite"),
        ("sqlite:///file::memory:?cache=shared&uri=true", "in-memory SQLite"),
    ],
)
def test_check_url_refuses_non_urls_and_in_memory_sqlite(url: str, match: str) -> None:
    with pytest.raises(RegistryError, match=match):
        check_url(url)
    with pytest.raises(RegistryError, match=match):
        create_engine(url)
    with pytest.raises(RegistryError, match=match):
        open_optuna_storage(url)


def test_check_url_creates_the_sqlite_folder(tmp_path: Path) -> None:
    u = check_url(f"sqlite:///{tmp_path}/a/b/studies.db")
    assert u.get_backend_name() == "sqlite"
    assert (tmp_path / "a" / "b").is_dir()


def test_missing_driver_is_a_registry_error() -> None:
    with pytest.raises(RegistryError, match=r"cannot open postgresql\+nosuchdriver"):
        create_engine("postgresql+nosuchdriver://u@localhost/db")


def test_engine_kwargs_measured_settings() -> None:
    assert engine_kwargs_for("sqlite:///x.db") == {"connect_args": {"timeout": 60}}
    assert engine_kwargs_for("postgresql+psycopg2://u@h/db") == {"pool_pre_ping": True}


def test_sqlite_engine_uses_wal_and_a_busy_timeout(tmp_path: Path) -> None:
    engine = create_engine(f"sqlite:///{tmp_path}/wal.db")
    try:
        with engine.connect() as conn:
            assert conn.execute(sa.text("PRAGMA journal_mode")).scalar() == "wal"
            assert conn.execute(sa.text("PRAGMA busy_timeout")).scalar() == 60000
    finally:
        engine.dispose()


# -- retries and root causes -------------------------------------------------------------------
def test_root_cause_follows_causes_and_stops_on_cycles() -> None:
    inner = ValueError("disk I/O error")
    middle = RuntimeError("middle")
    middle.__cause__ = inner
    outer = AssertionError("Should not reach.")
    outer.__context__ = middle
    assert root_cause(outer) is inner
    assert root_cause(inner) is inner
    a, b = KeyError("a"), KeyError("b")
    a.__cause__, b.__cause__ = b, a
    assert root_cause(a) is b


def test_retrying_retries_then_succeeds(no_sleep: None) -> None:
    calls = []

    def flaky() -> str:
        calls.append(1)
        if len(calls) < 3:
            raise UnboundLocalError("local variable 'x' referenced before assignment")
        return "ok"

    assert retrying("flaky", flaky) == "ok"
    assert len(calls) == 3


def test_retrying_gives_up_with_the_root_cause(no_sleep: None) -> None:
    calls = []

    def always() -> None:
        calls.append(1)
        try:
            raise sa.exc.OperationalError("INSERT …", {}, Exception("database is locked"))
        except sa.exc.OperationalError as exc:
            raise AssertionError("Should not reach.") from exc

    with pytest.raises(
        RegistryError, match=r"creating x failed after 3 attempts: OperationalError: .*database is locked"
    ) as e:
        retrying("creating x", always, attempts=3)
    assert len(calls) == 3
    assert isinstance(e.value.__cause__, AssertionError)


@pytest.mark.parametrize("exc", [TypeError("bug"), AttributeError("bug"), RegistryError("mine")])
def test_retrying_does_not_retry_programming_or_registry_errors(exc: Exception, no_sleep: None) -> None:
    calls = []

    def fail() -> None:
        calls.append(1)
        raise exc

    with pytest.raises(type(exc)):
        retrying("x", fail)
    assert calls == [1]


# -- insert_ignore -----------------------------------------------------------------------------
def test_insert_ignore_inserts_once(any_url: str) -> None:
    meta = sa.MetaData()
    table = sa.Table("t", meta, sa.Column("k", sa.String(10), primary_key=True), sa.Column("v", sa.Integer))
    engine = create_engine(any_url)
    try:
        meta.create_all(engine)
        assert insert_ignore(engine, table, {"k": "a", "v": 1}) is True
        assert insert_ignore(engine, table, {"k": "a", "v": 2}) is False
        with engine.connect() as conn:
            assert conn.execute(sa.select(table.c.k, table.c.v)).all() == [("a", 1)]
    finally:
        engine.dispose()


# -- the Optuna storage ------------------------------------------------------------------------
def test_heartbeat_settings_are_validated() -> None:
    assert HeartbeatSettings() == HeartbeatSettings(interval=30, grace_period=120, max_retry=2)
    for bad in ({"interval": 0}, {"grace_period": 0}, {"max_retry": -1}, {"interval": 1.5}, {"interval": True}):
        with pytest.raises(ConfigError, match=f"HeartbeatSettings.{next(iter(bad))}"):
            HeartbeatSettings(**bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        HeartbeatSettings(30)  # type: ignore[misc]  # keyword-only


def test_open_optuna_storage_without_heartbeat(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/new/folder/studies.db"
    storage = open_optuna_storage(url)
    try:
        assert isinstance(storage, optuna.storages.RDBStorage)
        assert storage.get_heartbeat_interval() is None
        optuna.create_study(study_name="s", storage=storage)
        assert [s.study_name for s in storage.get_all_studies()] == ["s"]
    finally:
        rdb_engine(storage).dispose()
    probe = sa.create_engine(url)  # no pragmas of its own
    try:
        with probe.connect() as conn:  # the factory switched the new file to WAL
            assert conn.execute(sa.text("PRAGMA journal_mode")).scalar() == "wal"
    finally:
        probe.dispose()


def test_open_optuna_storage_with_heartbeat(any_url: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", optuna.exceptions.ExperimentalWarning)  # silenced by the factory
        storage = open_optuna_storage(any_url, heartbeat=HeartbeatSettings(interval=7, grace_period=21, max_retry=0))
        retrying_storage = open_optuna_storage(any_url, heartbeat=HeartbeatSettings(max_retry=1))
    assert storage.get_heartbeat_interval() == 7
    assert storage.grace_period == 21
    # the stale-trial callback re-queues a killed trial at most max_retry times
    study = optuna.create_study(study_name="hb", storage=storage)
    with pytest.warns(UserWarning, match="Heartbeat of storage"):  # ask() outside optimize()
        trial = study.ask()
    study.tell(trial, state=optuna.trial.TrialState.FAIL)
    frozen = study.get_trials()[0]
    no_retry = storage.get_heartbeat_stale_trial_callback()
    assert isinstance(no_retry, optuna.storages.RetryHeartbeatStaleTrialCallback)
    no_retry(study, frozen)
    assert len(study.get_trials()) == 1
    retry = retrying_storage.get_heartbeat_stale_trial_callback()
    assert retry is not None
    retry(study, frozen)
    trials = study.get_trials()
    assert [t.state for t in trials] == [optuna.trial.TrialState.FAIL, optuna.trial.TrialState.WAITING]
    rdb_engine(storage).dispose()
    rdb_engine(retrying_storage).dispose()


def test_open_optuna_storage_gives_up_with_a_registry_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, no_sleep: None
) -> None:
    def locked(*_a: object, **_k: object) -> None:
        raise sa.exc.OperationalError("CREATE TABLE …", {}, Exception("database is locked"))

    monkeypatch.setattr(optuna.storages, "RDBStorage", locked)
    with pytest.raises(RegistryError, match=r"opening the Optuna storage failed .*database is locked"):
        open_optuna_storage(f"sqlite:///{tmp_path}/locked.db")
