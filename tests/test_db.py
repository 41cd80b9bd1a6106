"""autorl._db: URL checks, engine settings, retries, race-safe inserts, the Optuna storage factory."""

from __future__ import annotations

import os
import time
import types
import uuid
import warnings
from pathlib import Path
from typing import Any

import optuna
import pytest
import sqlalchemy as sa

import autorl._db as db
import autorl._db._retry as db_retry  # its time.sleep is what the retries wait with
import autorl._optuna_compat as compat
from autorl._db import (
    HeartbeatSettings,
    check_url,
    create_engine,
    engine_kwargs_for,
    insert_ignore,
    retrying,
    root_cause,
)
from autorl._optuna_compat import open_optuna_storage, rdb_engine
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
    import time

    monkeypatch.setattr(db_retry, "time", types.SimpleNamespace(sleep=lambda _s: None, monotonic=time.monotonic))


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


def test_engine_kwargs_measured_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("AUTORL_DB_CONNECT_TIMEOUT", raising=False)
    assert engine_kwargs_for("sqlite:///x.db") == {"connect_args": {"timeout": 60}}
    monkeypatch.delenv("AUTORL_DB_CONNECTIONS", raising=False)
    expected = {
        "pool_size": 2,
        "max_overflow": 0,
        "pool_timeout": db.POOL_WAIT_S,
        "pool_pre_ping": True,
        "connect_args": {"connect_timeout": 10},
    }
    assert db.server_engine_kwargs("mysql+pymysql://u@h/db") == expected
    expected["connect_args"]["application_name"] = f"autorl pid {os.getpid()}"  # pg_stat_activity tells who
    assert db.server_engine_kwargs("postgresql+psycopg2://u@h/db") == expected
    expected["connect_args"]["prepare_threshold"] = None  # psycopg 3: nothing PgBouncer's transaction pooling breaks
    assert db.server_engine_kwargs("postgresql://u@h/db") == expected
    url = f"postgresql+psycopg2://u@h/db_{uuid.uuid4().hex[:8]}"
    try:
        pool = engine_kwargs_for(url)["pool"]  # what Optuna's storage gets: the process's pool for the URL
        assert pool is create_engine(url).pool and pool is engine_kwargs_for(url)["pool"]
        assert pool.size() == 2 and pool._max_overflow == 0 and pool._pre_ping
    finally:
        db.close_pools(url)


def test_the_connect_timeout_comes_from_the_spec_then_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AUTORL_DB_CONNECT_TIMEOUT", "2.5")
    assert db.connect_timeout() == 2.5
    assert db.server_engine_kwargs("mysql://u@h/db")["connect_args"] == {"connect_timeout": 3}  # whole seconds
    try:
        db.set_connect_timeout(7)
        assert db.connect_timeout() == 7
    finally:
        db.set_connect_timeout(None)
    assert db.connect_timeout() == 2.5
    with pytest.raises(ConfigError, match="connect_timeout: must be > 0"):
        db.set_connect_timeout(0)
    for bad in ("soon", "0", "-1", "nan"):
        monkeypatch.setenv("AUTORL_DB_CONNECT_TIMEOUT", bad)
        with pytest.raises(RegistryError, match="AUTORL_DB_CONNECT_TIMEOUT"):
            db.connect_timeout()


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

    monkeypatch.setattr(optuna.storages.RDBStorage, "__init__", locked)
    with pytest.raises(RegistryError, match=r"opening the Optuna storage failed .*database is locked"):
        open_optuna_storage(f"sqlite:///{tmp_path}/locked.db")


# -- the database's clock ----------------------------------------------------------------------
def test_db_now_is_the_servers_clock_not_the_clients(any_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import time

    engine = create_engine(any_url)
    try:
        real = time.time()
        monkeypatch.setattr(time, "time", lambda: real + 600.0)  # this client's clock runs 10 minutes ahead
        monkeypatch.setenv("TZ", "Asia/Tokyo")
        time.tzset()
        now = db.read_db_now(engine)
        assert abs(now - real) < 5.0
        with engine.connect() as conn:  # the expression evaluates inside any statement
            inside = conn.execute(sa.select(db.db_now(engine) + 1.0)).scalar_one()
        assert abs(inside - real - 1.0) < 5.0
    finally:
        monkeypatch.undo()
        time.tzset()
        engine.dispose()


def test_db_now_refuses_other_databases() -> None:
    with pytest.raises(RegistryError, match="mysql database is not supported"):
        db.db_now("mysql")


# -- transient errors ---------------------------------------------------------------------------
def _op(message: str, orig: BaseException | None = None) -> sa.exc.OperationalError:
    return sa.exc.OperationalError("SELECT 1", {}, orig if orig is not None else Exception(message))


def _storage_internal(cause: BaseException) -> BaseException:
    try:
        raise optuna.exceptions.StorageInternalError("commit failed") from cause
    except optuna.exceptions.StorageInternalError as exc:
        return exc


def _transient_cases() -> list[tuple[BaseException, bool]]:
    import sqlite3

    import psycopg
    import psycopg2

    return [
        (_op("x", psycopg.OperationalError("server closed the connection unexpectedly")), True),
        (_op("x", psycopg2.OperationalError("could not connect to server: Connection refused")), True),
        (sa.exc.InterfaceError("SELECT 1", {}, psycopg2.InterfaceError("connection already closed")), True),
        (sa.exc.DisconnectionError("pre-ping failed"), True),
        (sa.exc.DBAPIError("SELECT 1", {}, Exception("gone"), connection_invalidated=True), True),
        (_op("x", sqlite3.OperationalError("database is locked")), True),
        (_storage_internal(_op("x", psycopg.OperationalError("terminating connection due to administrator"))), True),
        (psycopg.OperationalError("connection refused"), True),  # a raw DB-API error
        (_op("x", sqlite3.OperationalError("no such table: studies")), False),
        (sa.exc.IntegrityError("INSERT", {}, Exception("duplicate key")), False),
        (sa.exc.ProgrammingError("SELECT", {}, psycopg.ProgrammingError("syntax error")), False),
        (_storage_internal(ValueError("too long")), False),
        (KeyError("no study"), False),
        (optuna.exceptions.UpdateFinishedTrialError("finished"), False),
    ]


def test_is_transient_knows_blips_from_bugs() -> None:
    for exc, expected in _transient_cases():
        assert db.is_transient(exc) is expected, repr(exc)


def test_retry_transient_retries_blips_only(monkeypatch: pytest.MonkeyPatch) -> None:
    import psycopg

    monkeypatch.setattr(db_retry.time, "sleep", lambda _s: None)
    calls: list[int] = []

    def flaky() -> str:
        calls.append(1)
        if len(calls) < 4:
            raise _op("x", psycopg.OperationalError("the database system is starting up"))
        return "ok"

    assert db.retry_transient("x", flaky) == "ok" and len(calls) == 4
    calls.clear()

    def bug() -> None:
        calls.append(1)
        raise sa.exc.IntegrityError("INSERT", {}, Exception("duplicate"))

    with pytest.raises(sa.exc.IntegrityError):
        db.retry_transient("x", bug)
    assert calls == [1]


def test_retry_transient_gives_up_after_its_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    import psycopg

    monkeypatch.setenv("AUTORL_DB_RETRY_SECONDS", "0.3")
    calls: list[int] = []

    def down() -> None:
        calls.append(1)
        raise _op("x", psycopg.OperationalError("connection refused"))

    import time

    t0 = time.monotonic()
    with pytest.raises(sa.exc.OperationalError):
        db.retry_transient("x", down)
    assert 0.25 < time.monotonic() - t0 < 3 and len(calls) >= 2


@pytest.mark.postgres
def test_postgres_engine_retries_reconnects_once_it_has_connected(
    postgres_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import psycopg2

    monkeypatch.setattr(db_retry.time, "sleep", lambda _s: None)
    engine = create_engine(postgres_url)
    try:
        with engine.connect() as conn:
            assert conn.execute(sa.text("SELECT 1")).scalar() == 1
        engine.dispose()  # every new connection now goes through do_connect again
        real = engine.dialect.connect
        fails = [2]

        def refusing(*a: object, **k: object) -> object:
            if fails[0] > 0:
                fails[0] -= 1
                raise psycopg2.OperationalError("connection refused (the server is restarting)")
            return real(*a, **k)

        monkeypatch.setattr(engine.dialect, "connect", refusing)
        with engine.connect() as conn:  # two refusals, then connected
            assert conn.execute(sa.text("SELECT 1")).scalar() == 1
        assert fails == [0]
    finally:
        engine.dispose()
    fresh = create_engine(postgres_url.rsplit("/", 1)[0] + "/no_such_database_here")
    try:
        with pytest.raises(sa.exc.OperationalError, match="no_such_database_here"):  # a first connect: no retry
            fresh.connect()
    finally:
        fresh.dispose()


# -- the retrying Optuna storage ----------------------------------------------------------------
@pytest.fixture
def storage(tmp_path: Path) -> Any:
    s = open_optuna_storage(f"sqlite:///{tmp_path}/retry.db")
    yield s
    rdb_engine(s).dispose()


def _blip() -> sa.exc.OperationalError:
    import psycopg

    return _op("x", psycopg.OperationalError("server closed the connection unexpectedly"))


def _flaky(monkeypatch: pytest.MonkeyPatch, name: str, *, fails: int = 1, commit_first: bool = False) -> list[int]:
    """Make ``RDBStorage.<name>`` (the base the retrying storage calls) fail ``fails`` times with
    a dropped connection; ``commit_first``: the first call runs (commits) and *then* fails, as
    when the connection drops after the commit and before its reply."""
    original = getattr(optuna.storages.RDBStorage, name)
    calls: list[int] = []

    def flaky(self: Any, *a: Any, **k: Any) -> Any:
        calls.append(1)
        if len(calls) <= fails:
            if commit_first:
                original(self, *a, **k)
            raise optuna.exceptions.StorageInternalError("commit failed") from _blip()
        return original(self, *a, **k)

    monkeypatch.setattr(optuna.storages.RDBStorage, name, flaky)
    monkeypatch.setattr(db_retry.time, "sleep", lambda _s: None)
    return calls


def test_open_optuna_storage_returns_the_retrying_storage(storage: Any, tmp_path: Path) -> None:
    import pickle

    assert isinstance(storage, compat.RetryingRDBStorage) and isinstance(storage, optuna.storages.RDBStorage)
    optuna.create_study(study_name="p", storage=storage)
    clone = pickle.loads(pickle.dumps(storage))  # Optuna pickles storages (e.g. to other processes)
    assert isinstance(clone, compat.RetryingRDBStorage)
    assert [s.study_name for s in clone.get_all_studies()] == ["p"]
    rdb_engine(clone).dispose()


@pytest.mark.parametrize(
    ("name", "call"),
    [
        ("record_heartbeat", lambda s, sid, tid: s.record_heartbeat(tid)),
        ("set_trial_intermediate_value", lambda s, sid, tid: s.set_trial_intermediate_value(tid, 3, 0.5)),
        ("set_trial_user_attr", lambda s, sid, tid: s.set_trial_user_attr(tid, "k", 1)),
        ("set_trial_system_attr", lambda s, sid, tid: s.set_trial_system_attr(tid, "k", 1)),
        ("get_trial", lambda s, sid, tid: s.get_trial(tid)),
        ("_get_trials", lambda s, sid, tid: s.get_all_trials(sid)),
        ("get_study_id_from_name", lambda s, sid, tid: s.get_study_id_from_name("r")),
        ("get_study_name_from_id", lambda s, sid, tid: s.get_study_name_from_id(sid)),
        ("get_study_directions", lambda s, sid, tid: s.get_study_directions(sid)),
        ("get_study_user_attrs", lambda s, sid, tid: s.get_study_user_attrs(sid)),
        ("get_study_system_attrs", lambda s, sid, tid: s.get_study_system_attrs(sid)),
        ("set_study_user_attr", lambda s, sid, tid: s.set_study_user_attr(sid, "k", 1)),
        ("set_study_system_attr", lambda s, sid, tid: s.set_study_system_attr(sid, "k", 1)),
        ("get_all_studies", lambda s, sid, tid: s.get_all_studies()),
        ("_get_stale_trial_ids", lambda s, sid, tid: s._get_stale_trial_ids(sid)),
        (
            "get_trial_id_from_study_id_trial_number",
            lambda s, sid, tid: s.get_trial_id_from_study_id_trial_number(sid, 0),
        ),
        (
            "set_trial_state_values",
            lambda s, sid, tid: s.set_trial_state_values(tid, optuna.trial.TrialState.COMPLETE, [1.0]),
        ),
    ],
)
def test_a_running_trials_storage_calls_outlive_a_blip(
    storage: Any, monkeypatch: pytest.MonkeyPatch, name: str, call: Any
) -> None:
    sid = storage.create_new_study([optuna.study.StudyDirection.MINIMIZE], "r")
    tid = storage.create_new_trial(sid)
    storage.heartbeat_interval = 60  # _get_stale_trial_ids needs one
    calls = _flaky(monkeypatch, name, fails=2)
    call(storage, sid, tid)
    assert len(calls) == 3  # two blips, then through


def test_non_transient_errors_are_not_retried(storage: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _flaky(monkeypatch, "get_study_id_from_name", fails=0)
    with pytest.raises(KeyError):
        storage.get_study_id_from_name("no such study")
    assert calls == [1]


def test_a_state_update_whose_reply_was_lost_is_not_an_error(storage: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    from optuna.trial import TrialState

    sid = storage.create_new_study([optuna.study.StudyDirection.MAXIMIZE], "s")
    tid = storage.create_new_trial(sid)
    calls = _flaky(monkeypatch, "set_trial_state_values", fails=1, commit_first=True)
    # the commit went through, the reply did not; the retry finds the trial finished as asked
    assert storage.set_trial_state_values(tid, TrialState.COMPLETE, [0.75]) is True
    assert len(calls) == 2
    trial = storage.get_trial(tid)
    assert (trial.state, trial.values) == (TrialState.COMPLETE, [0.75])
    # a trial finished otherwise (say FAILed by another worker) is still refused
    other = storage.create_new_trial(sid)
    storage.set_trial_state_values(other, TrialState.FAIL)
    _flaky(monkeypatch, "set_trial_state_values", fails=1)
    with pytest.raises(optuna.exceptions.UpdateFinishedTrialError):
        storage.set_trial_state_values(other, TrialState.COMPLETE, [1.0])


def test_trial_creation_is_retried_without_duplicates(storage: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    study = optuna.create_study(study_name="c", storage=storage)
    calls = _flaky(monkeypatch, "_create_new_trial", fails=1, commit_first=True)
    trial = study.ask()  # the insert committed, its reply was lost: the token finds it
    assert len(calls) == 1  # found by its token: not inserted again
    _flaky(monkeypatch, "_create_new_trial", fails=1)  # failed before committing: inserted on the retry
    second = study.ask()
    trials = study.get_trials()
    assert [t.number for t in trials] == [trial.number, second.number] == [0, 1]
    tokens = {t.system_attrs[compat.CREATE_TOKEN_ATTR] for t in trials}
    assert len(tokens) == 2
    assert all(t.state == optuna.trial.TrialState.RUNNING for t in trials)


def test_the_heartbeat_thread_survives_a_blip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Optuna's heartbeat thread has no ``try``: one failed ``record_heartbeat`` ends it and the
    trial, alive, goes stale. The retrying storage keeps it beating."""
    import threading
    import time

    storage = open_optuna_storage(
        f"sqlite:///{tmp_path}/hb.db", heartbeat=HeartbeatSettings(interval=1, grace_period=60)
    )
    died: list[BaseException | None] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: died.append(args.exc_value))
    monkeypatch.setenv("AUTORL_DB_RETRY_SECONDS", "0.2")  # even past its retry budget, it does not raise
    original = optuna.storages.RDBStorage.record_heartbeat
    beats: list[float] = []

    def flaky(self: Any, trial_id: int) -> None:
        beats.append(time.monotonic())
        if len(beats) <= 3:
            raise optuna.exceptions.StorageInternalError("commit failed") from _blip()
        original(self, trial_id)

    monkeypatch.setattr(optuna.storages.RDBStorage, "record_heartbeat", flaky)
    study = optuna.create_study(study_name="hb", storage=storage)
    study.optimize(lambda _t: time.sleep(2.5) or 1.0, n_trials=1)
    assert died == []
    assert len(beats) >= 4  # the beats after the failed ones were recorded
    from autorl._optuna_compat import trial_heartbeats, trial_id

    assert trial_heartbeats(study).keys() == {trial_id(study.trials[0])}
    assert study.trials[0].state == optuna.trial.TrialState.COMPLETE
    rdb_engine(storage).dispose()


def test_the_retry_budget_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    assert db.retry_seconds() == db.TRANSIENT_RETRY_SECONDS == 30.0
    monkeypatch.setenv("AUTORL_DB_RETRY_SECONDS", "2.5")
    assert db.retry_seconds() == 2.5
    for bad in ("soon", "-1", "nan"):
        monkeypatch.setenv("AUTORL_DB_RETRY_SECONDS", bad)
        with pytest.raises(RegistryError, match="AUTORL_DB_RETRY_SECONDS="):
            db.retry_seconds()


# -- the connection budget (issue 28) ------------------------------------------------------------
def test_retrying_waits_for_an_unavailable_database_beyond_its_attempts(
    no_sleep: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    import psycopg

    monkeypatch.setenv("AUTORL_DB_RETRY_SECONDS", "30")
    calls = []

    def crowded() -> str:
        calls.append(1)
        if len(calls) < 12:  # more than the 8 attempts that used to give up ("too many clients" at 26 workers)
            raise _op("x", psycopg.OperationalError("FATAL:  sorry, too many clients already"))
        return "in"

    assert retrying("creating the study tables", crowded) == "in"
    assert len(calls) == 12
    monkeypatch.setenv("AUTORL_DB_RETRY_SECONDS", "0")  # no budget: the attempts decide, as before
    calls.clear()
    with pytest.raises(RegistryError, match=r"failed after 8 attempts: OperationalError: .*too many clients"):
        retrying("creating the study tables", crowded)


def test_the_budget_comes_from_the_spec_then_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("AUTORL_DB_CONNECTIONS", raising=False)
    assert db.connections() == db.CONNECTIONS_PER_PROCESS == 2
    monkeypatch.setenv("AUTORL_DB_CONNECTIONS", "3")
    assert db.connections() == 3
    try:
        db.set_connections(1)
        assert db.connections() == 1
    finally:
        db.set_connections(None)
    with pytest.raises(ConfigError, match=r"storage\.connections: must be an integer ≥ 1"):
        db.set_connections(0)
    for bad in ("two", "0"):
        monkeypatch.setenv("AUTORL_DB_CONNECTIONS", bad)
        with pytest.raises(RegistryError, match="AUTORL_DB_CONNECTIONS"):
            db.connections()


def _autorl_connections(admin: sa.Engine, database: str) -> int:
    with admin.connect() as conn:
        q = "SELECT count(*) FROM pg_stat_activity WHERE datname = :d AND application_name = :a"
        return int(conn.execute(sa.text(q), {"d": database, "a": f"autorl pid {os.getpid()}"}).scalar_one())


@pytest.mark.postgres
def test_a_process_holds_at_most_its_budget_whatever_it_opens(postgres_url: str) -> None:
    """Optuna's storage with heartbeats, a second Optuna storage (the registry's), our engines, from
    four threads at once: never more than 2 connections in ``pg_stat_activity``, and all of them work."""
    import threading

    from autorl.study._ledger import Ledger

    database = sa.make_url(postgres_url).database
    admin = sa.create_engine(postgres_url.rsplit("/", 1)[0] + "/postgres", poolclass=sa.pool.NullPool)
    study = optuna.create_study(
        study_name="b",
        storage=open_optuna_storage(postgres_url, heartbeat=HeartbeatSettings(interval=1)),
        direction="maximize",
    )
    registry_storage = open_optuna_storage(postgres_url)
    ledger = Ledger(postgres_url)
    peak, stop, errors = [0], threading.Event(), []

    def watch() -> None:
        while not stop.wait(0.02):
            peak[0] = max(peak[0], _autorl_connections(admin, database))

    def work(i: int) -> None:
        try:
            for _ in range(15):
                if i == 0:
                    study.tell(study.ask(), 1.0)
                elif i == 1:
                    registry_storage.get_all_studies()
                elif i == 2:
                    ledger.referenced_keys()
                else:
                    with create_engine(postgres_url).connect() as conn:
                        conn.execute(sa.text("SELECT pg_sleep(0.01)"))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    watcher = threading.Thread(target=watch)
    watcher.start()
    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    ledger.dispose()
    assert errors == []
    assert 1 <= peak[0] <= 2
    assert len(study.trials) == 15
    db.close_pools(postgres_url)
    assert _autorl_connections(admin, database) == 0  # close_pools lets them go
    admin.dispose()


@pytest.mark.postgres
def test_a_short_lived_pool_keeps_no_connection_and_bounds_the_open_ones(postgres_url: str) -> None:
    import threading

    database = sa.make_url(postgres_url).database
    admin = sa.create_engine(postgres_url.rsplit("/", 1)[0] + "/postgres", poolclass=sa.pool.NullPool)
    db.set_pool_mode("short-lived")
    try:
        engine = create_engine(postgres_url)
        assert isinstance(engine.pool, db.ShortLivedPool)
        seen = []

        def query() -> None:
            with engine.connect() as conn:
                conn.execute(sa.text("SELECT pg_sleep(0.3)"))

        threads = [threading.Thread(target=query) for _ in range(5)]
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            seen.append(_autorl_connections(admin, database))
            time.sleep(0.02)
        for t in threads:
            t.join()
        assert max(seen) == 2  # five at once, never more than two open
        assert _autorl_connections(admin, database) == 0  # none at rest
    finally:
        db.set_pool_mode("pooled")
        db.close_pools(postgres_url)
        admin.dispose()
    with pytest.raises(ValueError, match="pool mode"):
        db.set_pool_mode("lots")
