"""Database plumbing shared by every stage: engines, retries, and the one Optuna storage factory.

Lives at the bottom of the house (imports only the stdlib, SQLAlchemy, Optuna and
:mod:`autorl.errors`), so that the registry (:mod:`autorl.latent`), the study runner and the
reports open their databases the same way. It owns:

* :func:`create_engine` — a SQLAlchemy engine (SQLite or PostgreSQL) with the settings below,
  after :func:`check_url` has refused URLs that cannot be shared;
* :func:`open_optuna_storage` — the only place an Optuna ``RDBStorage`` is created, with or
  without heartbeats (:class:`HeartbeatSettings`);
* :func:`retrying`, :func:`insert_ignore` and :func:`root_cause` — race-safe creation and
  inserts, and the error that really happened;
* :func:`is_transient` and :func:`retry_transient` — which errors a database blip (dropped
  connection, server restart, SQLite lock) raises, and retrying them with backoff for up to
  :data:`TRANSIENT_RETRY_SECONDS`; :class:`RetryingRDBStorage` applies that to every Optuna
  storage call a running trial makes (its heartbeat included);
* :func:`db_now` — the database's clock as a SQL expression (epoch seconds), so that leases
  and ages never depend on a client's clock or time zone.

Storage settings measured here (DESIGN.md §5):

* SQLite holds a few local workers with a connect timeout ≥ 5 s (we use 60, and a 60 s
  ``busy_timeout``) and WAL (switched on once per file; a busy database keeps its mode);
  in-memory SQLite is refused because it cannot be shared between connections or processes;
* PostgreSQL gets ``pool_pre_ping`` (the engine survives a server restart), and once an engine
  has connected, a failed reconnect is retried for up to :data:`TRANSIENT_RETRY_SECONDS` (a
  restarting server refuses connections for a second or two; nothing was sent, so it is safe);
* heartbeats plus ``RetryHeartbeatStaleTrialCallback`` re-queue a killed worker's trial once
  someone calls ``fail_stale_trials``;
* processes creating tables or studies at the same moment on a fresh database crash (SQLite
  and PostgreSQL alike), and Optuna sometimes turns storage errors into
  ``UnboundLocalError`` or ``AssertionError("Should not reach.")``. Creation therefore
  retries with jitter (:func:`retrying`), treats "already exists"/duplicate errors as
  success, and reports the root cause when it finally gives up.

**Size.** Over the 600-line guide on purpose: the engine settings, the transient-error policy,
the database clock and the Optuna storage built on them are one policy ("what a blip is and how
long we wait for it"), and ~230 of the lines are ``RetryingRDBStorage``'s one-method-per-Optuna-call
overrides, each a two-line delegation to that policy; splitting them from it would put the rule
and its only users in different files.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as dt
import logging
import math
import os
import random
import sqlite3
import time
import uuid
import warnings
from collections.abc import Callable, Container, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.dialects import postgresql, sqlite

from autorl._redact import redact_text
from autorl.errors import ConfigError, RegistryError

if TYPE_CHECKING:  # Optuna is imported on first use: `import autorl.latent` stays light
    import optuna

    class RetryingRDBStorage(optuna.storages.RDBStorage):
        """Defined by ``_define_retrying_storage`` on first use (module ``__getattr__``)."""

        retry_seconds: float | None


__all__ = [
    "CONNECT_TIMEOUT_S",
    "CREATE_TOKEN_ATTR",
    "SQLITE_BUSY_TIMEOUT_MS",
    "SQLITE_CONNECT_TIMEOUT_S",
    "TRANSIENT_RETRY_SECONDS",
    "HeartbeatSettings",
    "RetryingRDBStorage",
    "check_url",
    "connect_timeout",
    "create_engine",
    "db_now",
    "engine_kwargs_for",
    "insert_ignore",
    "is_transient",
    "open_optuna_storage",
    "read_db_now",
    "retry_seconds",
    "retry_transient",
    "retrying",
    "root_cause",
    "set_connect_timeout",
]

_log = logging.getLogger("autorl.db")
T = TypeVar("T")

SQLITE_CONNECT_TIMEOUT_S = 60
"""``sqlite3.connect(timeout=…)``: how long a writer waits for the lock (DESIGN.md §5 wants ≥ 5)."""
SQLITE_BUSY_TIMEOUT_MS = 60_000
"""``PRAGMA busy_timeout`` set on every connection of :func:`create_engine`'s engines."""


# -- errors ---------------------------------------------------------------------------------
def root_cause(exc: BaseException) -> BaseException:
    """The innermost ``__cause__``/``__context__`` (Optuna hides storage errors behind others); a
    context suppressed with ``raise … from None`` is not followed."""
    seen = {id(exc)}
    while True:
        nxt = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)
        if nxt is None or id(nxt) in seen:
            return exc
        seen.add(id(nxt))
        exc = nxt


def _describe(exc: BaseException) -> str:
    cause = root_cause(exc)
    text = str(cause).strip().splitlines()
    first = redact_text(text[0]) if text else ""  # a driver's message may quote the URL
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


# -- transient errors (database blips) ----------------------------------------------------------
TRANSIENT_RETRY_SECONDS = 30.0
"""How long a blip is retried before the error is let through (``AUTORL_DB_RETRY_SECONDS``)."""

_SQLITE_TRANSIENT = ("database is locked", "database table is locked", "database is busy")


def retry_seconds() -> float:
    """The retry budget: ``AUTORL_DB_RETRY_SECONDS`` when set (> 0), else :data:`TRANSIENT_RETRY_SECONDS`."""
    raw = os.environ.get("AUTORL_DB_RETRY_SECONDS", "")
    try:
        value = float(raw) if raw else TRANSIENT_RETRY_SECONDS
    except ValueError:
        raise RegistryError(f"AUTORL_DB_RETRY_SECONDS={raw!r}: expected a number of seconds") from None
    if not value >= 0:  # also refuses nan
        raise RegistryError(f"AUTORL_DB_RETRY_SECONDS={raw!r}: must be ≥ 0")
    return value


CONNECT_TIMEOUT_S = 10.0
"""How long opening one database connection may take before it fails (``AUTORL_DB_CONNECT_TIMEOUT``, or
a spec's ``storage.connect_timeout``): a server that accepts TCP and never answers fails in seconds,
not never. libpq rounds it up to whole seconds, at least 2."""

_connect_timeout: float | None = None


def set_connect_timeout(seconds: float | None) -> None:
    """This process's connect timeout (a spec's ``storage.connect_timeout``); None: back to
    ``AUTORL_DB_CONNECT_TIMEOUT`` / :data:`CONNECT_TIMEOUT_S`. Engines created afterwards use it."""
    global _connect_timeout
    if seconds is not None and not seconds > 0:
        raise ConfigError("storage", "connect_timeout", "must be > 0 seconds", seconds)
    _connect_timeout = seconds


def connect_timeout() -> float:
    """The connect timeout in force: :func:`set_connect_timeout`, else ``AUTORL_DB_CONNECT_TIMEOUT`` when
    set (> 0), else :data:`CONNECT_TIMEOUT_S`."""
    if _connect_timeout is not None:
        return _connect_timeout
    raw = os.environ.get("AUTORL_DB_CONNECT_TIMEOUT", "")
    try:
        value = float(raw) if raw else CONNECT_TIMEOUT_S
    except ValueError:
        raise RegistryError(f"AUTORL_DB_CONNECT_TIMEOUT={raw!r}: expected a number of seconds") from None
    if not value > 0:  # also refuses nan
        raise RegistryError(f"AUTORL_DB_CONNECT_TIMEOUT={raw!r}: must be > 0")
    return value


def _chain(exc: BaseException) -> list[BaseException]:
    out, seen = [], set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        out.append(cur)
        cur = cur.__cause__ or cur.__context__
    return out


def _transient_dbapi(orig: BaseException) -> bool:
    """A DB-API error worth retrying: SQLite only when locked/busy, other drivers' operational and
    interface errors (connection refused or lost, server shutting down or starting up,
    serialization failure, deadlock)."""
    if isinstance(orig, sqlite3.Error):
        return isinstance(orig, sqlite3.OperationalError) and any(m in str(orig).lower() for m in _SQLITE_TRANSIENT)
    names = {cls.__name__ for cls in type(orig).__mro__}
    return bool(names & {"OperationalError", "InterfaceError"})


def is_transient(exc: BaseException) -> bool:
    """Whether ``exc`` (or an error it was raised from) is a database blip that a retry may outlive.

    True for SQLAlchemy's ``DisconnectionError`` and pool ``TimeoutError``, any DB-API error that
    invalidated its connection, and ``OperationalError``/``InterfaceError`` from the driver
    (on SQLite only "database is locked/busy": its other operational errors, such as a missing
    table, are not blips). Optuna's ``StorageInternalError`` is looked through to its cause.
    """
    for e in _chain(exc):
        if isinstance(e, (sa.exc.DisconnectionError, sa.exc.TimeoutError)):
            return True
        if isinstance(e, sa.exc.DBAPIError):
            if e.connection_invalidated:
                return True
            if isinstance(e, (sa.exc.OperationalError, sa.exc.InterfaceError)):
                return e.orig is not None and _transient_dbapi(e.orig)
            return False
        if type(e).__module__.split(".")[0] in ("sqlite3", "psycopg", "psycopg2") and _transient_dbapi(e):
            return True
    return False


def retry_transient(
    what: str,
    fn: Callable[[], T],
    *,
    seconds: float | None = None,
    first_delay: float = 0.1,
    max_delay: float = 2.0,
) -> T:
    """Call ``fn``, retrying transient database errors (:func:`is_transient`) with jittered
    exponential backoff (``first_delay`` doubling up to ``max_delay``) for up to ``seconds``
    (default :func:`retry_seconds`); then, or at once for any other error, ``fn``'s error propagates.

    Only for idempotent ``fn`` (reads, upserts, conditional updates whose row count the caller
    re-checks): a retried statement may have committed before its connection dropped.
    """
    budget = retry_seconds() if seconds is None else float(seconds)
    deadline = time.monotonic() + budget
    delay = first_delay
    attempt = 0
    while True:
        try:
            return fn()
        except Exception as exc:
            if not is_transient(exc):
                raise
            attempt += 1
            left = deadline - time.monotonic()
            if left <= 0:
                _log.warning("%s: still failing after %.0f s (%s); giving up", what, budget, _describe(exc))
                raise
            if attempt == 1:
                _log.warning("%s: database unavailable (%s); retrying for up to %.0f s", what, _describe(exc), budget)
            else:
                _log.debug("%s: attempt %d failed (%s)", what, attempt, _describe(exc))
            time.sleep(min(left, delay * (0.5 + random.random())))
            delay = min(max_delay, delay * 2)


# -- the database's clock ----------------------------------------------------------------------
def _dialect_name(bind: sa.Engine | sa.Connection | sa.Dialect | str) -> str:
    if isinstance(bind, str):
        return bind
    if isinstance(bind, (sa.Engine, sa.Connection)):
        return bind.dialect.name
    return bind.name


def db_now(bind: sa.Engine | sa.Connection | sa.Dialect | str) -> sa.ColumnElement[float]:
    """The database server's current time in epoch seconds, as a SQL expression of that dialect.

    SQLite: ``(julianday('now') - 2440587.5) * 86400.0`` (UTC, millisecond resolution; the
    same value throughout one statement). PostgreSQL: ``extract(epoch from clock_timestamp())``
    (UTC, the wall clock at evaluation). Neither depends on a client's clock or ``TZ``. Used
    inside statements (``lease_expires = db_now + lease``, ``WHERE lease_expires < db_now``).

    Raises:
        RegistryError: another database (only SQLite and PostgreSQL are supported).
    """
    name = _dialect_name(bind)
    if name == "sqlite":
        return sa.literal_column("((julianday('now') - 2440587.5) * 86400.0)", type_=sa.Float(precision=53))
    if name == "postgresql":
        return sa.cast(sa.func.extract("epoch", sa.func.clock_timestamp()), sa.Float(precision=53))
    raise RegistryError(f"storage: the {name} database is not supported (SQLite or PostgreSQL)")


def read_db_now(engine: sa.Engine) -> float:
    """:func:`db_now`, evaluated (one ``SELECT``; transient errors retried)."""

    def read() -> float:
        with engine.connect() as conn:
            return float(conn.execute(sa.select(db_now(engine))).scalar_one())

    return retry_transient("reading the database clock", read)


# -- engines --------------------------------------------------------------------------------
def engine_kwargs_for(url: str) -> dict[str, Any]:
    """Engine settings measured in DESIGN.md §5: SQLite timeout 60 s (a lock wait: the file is
    local); for servers pre-ping and a connect timeout (:func:`connect_timeout`) on every connection."""
    backend = sa.make_url(url).get_backend_name()
    if backend == "sqlite":
        return {"connect_args": {"timeout": SQLITE_CONNECT_TIMEOUT_S}}
    # libpq (psycopg, psycopg2) and the MySQL drivers take whole seconds
    return {"pool_pre_ping": True, "connect_args": {"connect_timeout": max(1, math.ceil(connect_timeout()))}}


def check_url(url: str) -> sa.URL:
    """The parsed ``url``; refuses non-URLs and in-memory SQLite, creates a SQLite file's folder.

    Raises:
        RegistryError: ``url`` is not a SQLAlchemy URL, or names an in-memory SQLite database.
    """
    try:
        u = sa.make_url(url)
    except (sa.exc.ArgumentError, ValueError) as exc:
        raise RegistryError(
            f"storage: {redact_text(url)!r} is not a SQLAlchemy URL ({redact_text(str(exc))})"
        ) from None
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
    else:
        retry_reconnects(engine)
    return engine


def retry_reconnects(engine: sa.Engine, *, connected: bool = False) -> None:
    """Once ``engine`` has connected, retry a failed *new* connection for up to :func:`retry_seconds`.

    A restarting server refuses connections for a moment; ``pool_pre_ping`` then finds every
    pooled connection dead and opens new ones, and without this the first statement after the
    restart fails. The very first connection is not retried (a wrong host or password fails at
    once), unless ``connected`` says the server has been reached before. Connecting sends no
    statement, so retrying it is always safe.
    """
    state = {"connected": connected}

    def do_connect(dialect: sa.Dialect, _record: Any, cargs: Any, cparams: Any) -> Any:
        if not state["connected"]:
            conn = dialect.connect(*cargs, **cparams)
            state["connected"] = True
            return conn

        def once() -> Any:
            try:
                return dialect.connect(*cargs, **cparams)
            except Exception as exc:
                # raw DB-API errors here: wrap them so is_transient classifies them like the rest;
                # the failed pre-ping this reconnect follows is not its cause
                exc.__suppress_context__ = True
                raise sa.exc.OperationalError(None, None, exc) from exc

        try:
            return retry_transient("reconnecting to the database", once)
        except sa.exc.OperationalError as exc:
            raise (exc.orig or exc) from None

    event.listen(engine, "do_connect", do_connect)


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


CREATE_TOKEN_ATTR = "autorl:create_token"
"""Trial system attribute that makes :class:`RetryingRDBStorage`'s trial creation idempotent."""

_RETRYING_STORAGE: Any = None


def __getattr__(name: str) -> Any:
    """``RetryingRDBStorage``, defined on first use (Optuna is imported lazily)."""
    if name == "RetryingRDBStorage":
        return _retrying_storage_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _same_values(stored: list[float] | None, wanted: Sequence[float] | None) -> bool:
    if wanted is None:
        return True
    if stored is None or len(stored) != len(wanted):
        return False
    return all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in zip(stored, wanted, strict=True))


def _retrying_storage_class() -> type[optuna.storages.RDBStorage]:
    global _RETRYING_STORAGE
    if _RETRYING_STORAGE is None:
        _RETRYING_STORAGE = _define_retrying_storage()
    cls: type[optuna.storages.RDBStorage] = _RETRYING_STORAGE
    return cls


def _define_retrying_storage() -> type[optuna.storages.RDBStorage]:
    import optuna
    from optuna.distributions import BaseDistribution
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.study import StudyDirection
    from optuna.trial import FrozenTrial, TrialState

    class RetryingRDBStorage(optuna.storages.RDBStorage):
        """An ``RDBStorage`` whose calls outlive a database blip (DESIGN.md §5).

        Every call a running trial makes — its heartbeat, reports, attributes, reads, the final
        state — retries transient errors (:func:`is_transient`: connection dropped, server
        restarting, SQLite locked) with backoff for up to ``retry_seconds`` (default
        :func:`retry_seconds`, 30 s). Without it, Optuna's heartbeat thread dies on the first
        failed ``record_heartbeat`` (``HeartbeatThread._record_heartbeat`` has no ``try``), the
        trial goes stale while its worker still trains it, and the next worker's
        ``fail_stale_trials`` FAILs it; any other failed call FAILs the trial or kills the worker.

        Each retried call is idempotent: attributes, params and intermediate values are
        upserts, heartbeats and reads repeat harmlessly, and ``set_trial_state_values`` whose
        first attempt committed before its connection dropped is recognised on the retry
        (``UpdateFinishedTrialError`` on a trial already in the requested state and values
        counts as success).

        **Trial creation** is never retried blindly: a retry of an insert that had committed
        would leave a second RUNNING trial that nobody runs. :meth:`_create_new_trial` tags the
        new trial with a fresh token (system attribute :data:`CREATE_TOKEN_ATTR`); after a
        transient failure it first looks the token up and returns that trial if the insert
        had committed, and only then tries again. (Optuna's own ``_create_new_trial`` also
        retries ``StorageInternalError`` up to five times inside one call; that loop is
        Optuna's and is left as it is.) A WAITING → RUNNING transition (``study.ask`` popping
        an enqueued trial) whose commit was lost reads as "someone else took it": that trial
        stays RUNNING without a heartbeat and the runner's reaper re-queues it.

        Private Optuna methods overridden here because ``_CachedStorage`` calls them on its
        backend (checked against Optuna 4.9.0, tested in ``tests/test_optuna_compat.py``):
        ``_create_new_trial``, ``_get_trials`` (behind ``get_all_trials``), ``_set_trial_param``,
        ``_get_best_trial_id``, ``_get_stale_trial_ids``.
        """

        retry_seconds: float | None

        def __init__(self, url: str, *, retry_seconds: float | None = None, **kwargs: Any) -> None:
            super().__init__(url, **kwargs)
            self.retry_seconds = retry_seconds
            self._retry_reconnects()

        def __setstate__(self, state: dict[Any, Any]) -> None:
            super().__setstate__(state)
            self._retry_reconnects()

        def _retry_reconnects(self) -> None:
            if self.engine.dialect.name != "sqlite":
                retry_reconnects(self.engine, connected=True)

        def _retry(self, what: str, fn: Callable[[], T]) -> T:
            return retry_transient(what, fn, seconds=self.retry_seconds)

        # -- heartbeat: never kills the heartbeat thread over a blip -----------------------
        def record_heartbeat(self, trial_id: int) -> None:
            beat = super().record_heartbeat
            try:
                self._retry(f"trial {trial_id}: recording a heartbeat", lambda: beat(trial_id))
            except Exception as exc:
                if not is_transient(exc):
                    raise
                # the thread beats again after its interval; raising would end it for good
                _log.warning("trial %d: heartbeat not recorded (%s); trying again next beat", trial_id, _describe(exc))

        def _get_stale_trial_ids(self, study_id: int) -> list[int]:
            stale = super()._get_stale_trial_ids
            return self._retry("looking for stale trials", lambda: stale(study_id))

        # -- trials --------------------------------------------------------------------------
        def _create_new_trial(self, study_id: int, template_trial: FrozenTrial | None = None) -> FrozenTrial:
            create = super()._create_new_trial
            token = uuid.uuid4().hex
            if template_trial is None:
                template = FrozenTrial(
                    number=-1,
                    state=TrialState.RUNNING,
                    value=None,
                    values=None,
                    datetime_start=dt.datetime.now(),
                    datetime_complete=None,
                    params={},
                    distributions={},
                    user_attrs={},
                    system_attrs={},
                    intermediate_values={},
                    trial_id=-1,
                )
            else:
                template = copy.deepcopy(template_trial)
            template.system_attrs = {**template.system_attrs, CREATE_TOKEN_ATTR: token}
            failed = False

            def attempt() -> FrozenTrial:
                nonlocal failed
                if failed:  # did the failed attempt commit after all?
                    for trial in super(RetryingRDBStorage, self)._get_trials(study_id, None, set(), -1):
                        if trial.system_attrs.get(CREATE_TOKEN_ATTR) == token:
                            return trial
                try:
                    return create(study_id, template)
                except Exception as exc:
                    failed = failed or is_transient(exc)
                    raise

            return self._retry("creating a trial", attempt)

        def set_trial_state_values(
            self, trial_id: int, state: TrialState, values: Sequence[float] | None = None
        ) -> bool:
            set_state = super().set_trial_state_values
            failed = False

            def attempt() -> bool:
                nonlocal failed
                try:
                    return set_state(trial_id, state, values)
                except UpdateFinishedTrialError:
                    if failed:  # the failed attempt had committed: is the trial as we wanted it?
                        stored = self.get_trial(trial_id)
                        if stored.state == state and _same_values(stored.values, values):
                            return True
                    raise
                except Exception as exc:
                    failed = failed or is_transient(exc)
                    raise

            return self._retry(f"trial {trial_id}: setting its state to {state.name}", attempt)

        def set_trial_intermediate_value(self, trial_id: int, step: int, intermediate_value: float) -> None:
            fn = super().set_trial_intermediate_value
            self._retry(f"trial {trial_id}: reporting step {step}", lambda: fn(trial_id, step, intermediate_value))

        def set_trial_user_attr(self, trial_id: int, key: str, value: Any) -> None:
            fn = super().set_trial_user_attr
            self._retry(f"trial {trial_id}: setting user attr {key!r}", lambda: fn(trial_id, key, value))

        def set_trial_system_attr(self, trial_id: int, key: str, value: Any) -> None:
            fn = super().set_trial_system_attr
            self._retry(f"trial {trial_id}: setting system attr {key!r}", lambda: fn(trial_id, key, value))

        def _set_trial_param(
            self,
            trial_id: int,
            param_name: str,
            param_value_internal: float,
            distribution: BaseDistribution,
            previous_distribution: BaseDistribution | None,
        ) -> None:
            fn = super()._set_trial_param
            self._retry(
                f"trial {trial_id}: setting param {param_name!r}",
                lambda: fn(trial_id, param_name, param_value_internal, distribution, previous_distribution),
            )

        def get_trial(self, trial_id: int) -> FrozenTrial:
            fn = super().get_trial
            return self._retry(f"reading trial {trial_id}", lambda: fn(trial_id))

        def _get_trials(
            self,
            study_id: int,
            states: Container[TrialState] | None,
            included_trial_ids: set[int],
            trial_id_greater_than: int,
        ) -> list[FrozenTrial]:
            fn = super()._get_trials
            return self._retry(
                "reading trials", lambda: fn(study_id, states, included_trial_ids, trial_id_greater_than)
            )

        def get_trial_id_from_study_id_trial_number(self, study_id: int, trial_number: int) -> int:
            fn = super().get_trial_id_from_study_id_trial_number
            return self._retry("reading a trial id", lambda: fn(study_id, trial_number))

        def get_trial_param(self, trial_id: int, param_name: str) -> float:
            fn = super().get_trial_param
            return self._retry(f"trial {trial_id}: reading param {param_name!r}", lambda: fn(trial_id, param_name))

        def get_trial_user_attrs(self, trial_id: int) -> dict[str, Any]:
            fn = super().get_trial_user_attrs
            return self._retry(f"trial {trial_id}: reading user attrs", lambda: fn(trial_id))

        def get_trial_system_attrs(self, trial_id: int) -> dict[str, Any]:
            fn = super().get_trial_system_attrs
            return self._retry(f"trial {trial_id}: reading system attrs", lambda: fn(trial_id))

        def _get_best_trial_id(self, study_id: int, direction: StudyDirection) -> int:
            fn = super()._get_best_trial_id
            return self._retry("reading the best trial", lambda: fn(study_id, direction))

        # -- studies -------------------------------------------------------------------------
        def get_study_id_from_name(self, study_name: str) -> int:
            fn = super().get_study_id_from_name
            return self._retry(f"reading study {study_name!r}", lambda: fn(study_name))

        def get_study_name_from_id(self, study_id: int) -> str:
            fn = super().get_study_name_from_id
            return self._retry(f"reading study {study_id}", lambda: fn(study_id))

        def get_study_directions(self, study_id: int) -> list[StudyDirection]:
            fn = super().get_study_directions
            return self._retry(f"reading study {study_id}'s directions", lambda: fn(study_id))

        def get_study_user_attrs(self, study_id: int) -> dict[str, Any]:
            fn = super().get_study_user_attrs
            return self._retry(f"reading study {study_id}'s user attrs", lambda: fn(study_id))

        def get_study_system_attrs(self, study_id: int) -> dict[str, Any]:
            fn = super().get_study_system_attrs
            return self._retry(f"reading study {study_id}'s system attrs", lambda: fn(study_id))

        def set_study_user_attr(self, study_id: int, key: str, value: Any) -> None:
            fn = super().set_study_user_attr
            self._retry(f"study {study_id}: setting user attr {key!r}", lambda: fn(study_id, key, value))

        def set_study_system_attr(self, study_id: int, key: str, value: Any) -> None:
            fn = super().set_study_system_attr
            self._retry(f"study {study_id}: setting system attr {key!r}", lambda: fn(study_id, key, value))

        def get_all_studies(self) -> list[Any]:  # list[FrozenStudy] (a private Optuna module)
            fn = super().get_all_studies
            return self._retry("reading the studies", fn)

    RetryingRDBStorage.__module__ = __name__  # picklable: found through the module's __getattr__
    RetryingRDBStorage.__qualname__ = "RetryingRDBStorage"
    return RetryingRDBStorage


def _open_rdb(url: str, heartbeat: HeartbeatSettings | None) -> optuna.storages.RDBStorage:
    import optuna

    storage_cls = _retrying_storage_class()
    if heartbeat is None:
        return storage_cls(url, engine_kwargs=engine_kwargs_for(url))
    with warnings.catch_warnings():  # heartbeats are "experimental" in Optuna since 2.9; we rely on them knowingly
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return storage_cls(
            url,
            engine_kwargs=engine_kwargs_for(url),
            heartbeat_interval=heartbeat.interval,
            grace_period=heartbeat.grace_period,
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                max_retry=heartbeat.max_retry
            ),
        )


def open_optuna_storage(url: str, *, heartbeat: HeartbeatSettings | None = None) -> optuna.storages.RDBStorage:
    """The Optuna storage on ``url`` with the §5 engine settings, created with retries.

    A :class:`RetryingRDBStorage` (an ``RDBStorage``): every call a running trial makes
    outlives a database blip of up to :func:`retry_seconds`. On SQLite the file's folder is
    created and the file switched to WAL (through :func:`create_engine`) before Optuna opens
    it. With ``heartbeat`` the storage records heartbeats and re-queues stale trials up to
    ``heartbeat.max_retry`` times; without it (the CVAE registry) it does neither.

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
