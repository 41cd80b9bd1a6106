"""Database plumbing shared by every stage: engines, retries, and the one Optuna storage factory.

Lives at the bottom of the house (imports only the stdlib, SQLAlchemy, Optuna and
:mod:`autorl.errors`), so that the registry (:mod:`autorl.latent`), the study runner and the
reports open their databases the same way. It owns:

* :func:`create_engine` — a SQLAlchemy engine (SQLite or PostgreSQL) with the settings below,
  after :func:`check_url` has refused URLs that cannot be shared;
* :func:`open_optuna_storage` — the only place an Optuna ``RDBStorage`` is created, with or
  without heartbeats (:class:`HeartbeatSettings`);
* :func:`retrying`, :func:`insert_ignore` and :func:`root_cause` — race-safe creation and
  inserts, and the error that really happened.

Storage settings measured here (DESIGN.md §5):

* SQLite holds a few local workers with a connect timeout ≥ 5 s (we use 60, and a 60 s
  ``busy_timeout``) and WAL (switched on once per file; a busy database keeps its mode);
  in-memory SQLite is refused because it cannot be shared between connections or processes;
* PostgreSQL gets ``pool_pre_ping`` (the engine survives a server restart);
* heartbeats plus ``RetryHeartbeatStaleTrialCallback`` re-queue a killed worker's trial once
  someone calls ``fail_stale_trials``;
* processes creating tables or studies at the same moment on a fresh database crash (SQLite
  and PostgreSQL alike), and Optuna sometimes turns storage errors into
  ``UnboundLocalError`` or ``AssertionError("Should not reach.")``. Creation therefore
  retries with jitter (:func:`retrying`), treats "already exists"/duplicate errors as
  success, and reports the root cause when it finally gives up.
"""

from __future__ import annotations

import contextlib
import logging
import random
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.dialects import postgresql, sqlite

from autorl.errors import ConfigError, RegistryError

if TYPE_CHECKING:  # Optuna is imported on first use: `import autorl.latent` stays light
    import optuna

__all__ = [
    "SQLITE_BUSY_TIMEOUT_MS",
    "SQLITE_CONNECT_TIMEOUT_S",
    "HeartbeatSettings",
    "check_url",
    "create_engine",
    "engine_kwargs_for",
    "insert_ignore",
    "open_optuna_storage",
    "retrying",
    "root_cause",
]

_log = logging.getLogger("autorl.db")
T = TypeVar("T")

SQLITE_CONNECT_TIMEOUT_S = 60
"""``sqlite3.connect(timeout=…)``: how long a writer waits for the lock (DESIGN.md §5 wants ≥ 5)."""
SQLITE_BUSY_TIMEOUT_MS = 60_000
"""``PRAGMA busy_timeout`` set on every connection of :func:`create_engine`'s engines."""


# -- errors ---------------------------------------------------------------------------------
def root_cause(exc: BaseException) -> BaseException:
    """The innermost ``__cause__``/``__context__`` (Optuna hides storage errors behind others)."""
    seen = {id(exc)}
    while True:
        nxt = exc.__cause__ or exc.__context__
        if nxt is None or id(nxt) in seen:
            return exc
        seen.add(id(nxt))
        exc = nxt


def _describe(exc: BaseException) -> str:
    cause = root_cause(exc)
    text = str(cause).strip().splitlines()
    first = text[0] if text else ""
    return f"{type(cause).__name__}: {first}" if first else type(cause).__name__


def retrying(what: str, fn: Callable[[], T], *, attempts: int = 8, base_delay: float = 0.05) -> T:
    """Call ``fn`` until it succeeds, retrying storage races with jittered exponential backoff.

    Retries SQLAlchemy/DB-API errors and the ``UnboundLocalError`` / ``AssertionError`` that
    Optuna raises in place of them; gives up with a :class:`RegistryError` naming the root
    cause. A :class:`RegistryError` from ``fn`` and programming errors (``TypeError``,
    ``AttributeError``, ``NameError``) propagate at once.
    """
    last: BaseException | None = None
    for attempt in range(attempts):
        try:
            return fn()
        except RegistryError:
            raise
        except UnboundLocalError as exc:  # Optuna's stand-in for a failed storage call
            last = exc
        except (TypeError, AttributeError, NameError):
            raise  # a programming error: retrying cannot help
        except Exception as exc:
            last = exc
        _log.debug("%s: attempt %d failed (%s); retrying", what, attempt + 1, _describe(last))
        if attempt + 1 < attempts:
            time.sleep(base_delay * (2**attempt) * (0.5 + random.random()))
    assert last is not None
    raise RegistryError(f"{what} failed after {attempts} attempts: {_describe(last)}") from last


# -- engines --------------------------------------------------------------------------------
def engine_kwargs_for(url: str) -> dict[str, Any]:
    """Engine settings measured in DESIGN.md §5: SQLite timeout 60 s; pre-ping for servers."""
    backend = sa.make_url(url).get_backend_name()
    if backend == "sqlite":
        return {"connect_args": {"timeout": SQLITE_CONNECT_TIMEOUT_S}}
    return {"pool_pre_ping": True}


def check_url(url: str) -> sa.URL:
    """The parsed ``url``; refuses non-URLs and in-memory SQLite, creates a SQLite file's folder.

    Raises:
        RegistryError: ``url`` is not a SQLAlchemy URL, or names an in-memory SQLite database.
    """
    try:
        u = sa.make_url(url)
    except (sa.exc.ArgumentError, ValueError) as exc:
        raise RegistryError(f"storage: {url!r} is not a SQLAlchemy URL ({exc})") from None
    if u.get_backend_name() == "sqlite":
        db = u.database or ""
        if db in ("", ":memory:") or db.startswith("file::memory:"):
            raise RegistryError(
                "storage: in-memory SQLite cannot be shared between connections or processes; use a file "
                "(sqlite:///path/to/studies.db)"
            )
        try:
            Path(db).expanduser().parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RegistryError(f"storage: cannot create the folder of {db!r} ({exc})") from None
    return u


def _set_sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cur = dbapi_connection.cursor()
    try:
        cur.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        # WAL is an optimisation (persistent per file); a busy database keeps its mode
        with contextlib.suppress(Exception):
            cur.execute("PRAGMA journal_mode = WAL")
    finally:
        cur.close()


def create_engine(url: str) -> sa.Engine:
    """A SQLAlchemy engine for ``url`` with the DESIGN.md §5 settings (WAL on SQLite).

    Raises:
        RegistryError: the URL is refused by :func:`check_url` or names a missing driver.
    """
    u = check_url(url)
    try:
        engine = sa.create_engine(u, **engine_kwargs_for(url))
    except (sa.exc.ArgumentError, sa.exc.NoSuchModuleError, ImportError) as exc:
        raise RegistryError(f"storage: cannot open {u.render_as_string(hide_password=True)} ({exc})") from None
    if u.get_backend_name() == "sqlite":
        event.listen(engine, "connect", _set_sqlite_pragmas)
    return engine


def insert_ignore(engine: sa.Engine, table: sa.Table, values: dict[str, Any]) -> bool:
    """``INSERT … ON CONFLICT DO NOTHING``; True when this call inserted the row."""
    name = engine.dialect.name
    stmt: Any
    if name == "sqlite":
        stmt = sqlite.insert(table).values(**values).on_conflict_do_nothing()
    elif name == "postgresql":
        stmt = postgresql.insert(table).values(**values).on_conflict_do_nothing()
    else:  # other backends: a plain INSERT whose unique violation means "someone else has it"
        try:
            with engine.begin() as conn:
                conn.execute(sa.insert(table).values(**values))
            return True
        except sa.exc.IntegrityError:
            return False
    with engine.begin() as conn:
        result = conn.execute(stmt)
    return bool(result.rowcount == 1)


# -- the Optuna storage ---------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class HeartbeatSettings:
    """Optuna heartbeats: how a killed worker's RUNNING trial is noticed and re-queued.

    Args:
        interval: Seconds between a running trial's heartbeats (``heartbeat_interval``).
        grace_period: Seconds without a heartbeat after which a trial is stale (FAILed by
            ``fail_stale_trials``); keep it a few intervals long.
        max_retry: Times a stale trial is re-queued (``RetryHeartbeatStaleTrialCallback``).

    The defaults are ``StorageSpec``'s (30 s, 120 s, 2 retries).

    Raises:
        ConfigError: a field is not an integer, or interval/grace_period < 1, max_retry < 0.
    """

    interval: int = 30
    grace_period: int = 120
    max_retry: int = 2

    def __post_init__(self) -> None:
        for name, low in (("interval", 1), ("grace_period", 1), ("max_retry", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError("HeartbeatSettings", name, f"must be an integer ≥ {low}", value)


def _open_rdb(url: str, heartbeat: HeartbeatSettings | None) -> optuna.storages.RDBStorage:
    import optuna

    if heartbeat is None:
        return optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs_for(url))
    with warnings.catch_warnings():  # heartbeats are "experimental" in Optuna since 2.9; we rely on them knowingly
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RDBStorage(
            url,
            engine_kwargs=engine_kwargs_for(url),
            heartbeat_interval=heartbeat.interval,
            grace_period=heartbeat.grace_period,
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                max_retry=heartbeat.max_retry
            ),
        )


def open_optuna_storage(url: str, *, heartbeat: HeartbeatSettings | None = None) -> optuna.storages.RDBStorage:
    """The Optuna ``RDBStorage`` on ``url`` with the §5 engine settings, created with retries.

    On SQLite the file's folder is created and the file switched to WAL (through
    :func:`create_engine`) before Optuna opens it. With ``heartbeat`` the storage records
    heartbeats and re-queues stale trials up to ``heartbeat.max_retry`` times; without it
    (the CVAE registry) it does neither.

    Raises:
        RegistryError: the URL is refused (not a URL, in-memory SQLite, missing driver), or the
            storage could not be opened after the retries (the message names the root cause).
    """
    engine = create_engine(url)  # refuses bad URLs and missing drivers at once, without retries
    try:
        if engine.dialect.name == "sqlite":
            # one connection runs the pragmas: WAL is persistent per file, so Optuna's own
            # engine (whose sqlite3 timeout of 60 s is its busy timeout) inherits it
            retrying("switching the SQLite storage to WAL", lambda: engine.connect().close())
    finally:
        engine.dispose()
    return retrying("opening the Optuna storage", lambda: _open_rdb(url, heartbeat))
