"""What autorl opens on a database: engines, the process's connection budget, the database's clock, inserts.

Part of :mod:`autorl._db` (its docstring has the settings and why); import from there.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.dialects import postgresql, sqlite

from autorl._db._retry import connect_timeout, retry_transient
from autorl._redact import redact_text
from autorl.errors import ConfigError, RegistryError

SQLITE_CONNECT_TIMEOUT_S = 60
"""``sqlite3.connect(timeout=…)``: how long a writer waits for the lock (DESIGN.md §5 wants ≥ 5)."""
SQLITE_BUSY_TIMEOUT_MS = 60_000
"""``PRAGMA busy_timeout`` set on every connection of :func:`create_engine`'s engines."""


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


# -- the connection budget ----------------------------------------------------------------------
CONNECTIONS_PER_PROCESS = 2
"""Database connections one process holds at most, at its peak, per server URL (``storage.connections``,
``AUTORL_DB_CONNECTIONS``): Optuna's storage, its heartbeat thread, the registry, the ledger and
the reaper all draw on this one pool (DESIGN.md §5, issue 28). A study of N worker processes
needs at most ``connections × (N + 1)`` server connections (the ``+ 1`` is ``autorl optimize``'s
own process, which starts the study and runs the held-out tests)."""

POOL_WAIT_S = 120.0
"""How long a thread waits for one of the process's pooled connections before the wait fails as a
transient error (then :func:`retry_transient` keeps trying); statements are short, so a wait of
more than a second means something holds a connection it should not."""

_connections: int | None = None


def _check_connections(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError("storage", "connections", f"must be an integer ≥ 1 ({where})", value)
    return value


def set_connections(n: int | None) -> None:
    """This process's connection budget (a spec's ``storage.connections``); None: back to
    ``AUTORL_DB_CONNECTIONS`` / :data:`CONNECTIONS_PER_PROCESS`. Pools created afterwards use it."""
    global _connections
    _connections = None if n is None else _check_connections(n, "storage.connections")


def connections() -> int:
    """The connection budget in force: :func:`set_connections`, else ``AUTORL_DB_CONNECTIONS`` when
    set, else :data:`CONNECTIONS_PER_PROCESS`."""
    if _connections is not None:
        return _connections
    raw = os.environ.get("AUTORL_DB_CONNECTIONS", "")
    if not raw:
        return CONNECTIONS_PER_PROCESS
    try:
        value = int(raw)
    except ValueError:
        raise RegistryError(f"AUTORL_DB_CONNECTIONS={raw!r}: expected a whole number of connections (≥ 1)") from None
    if value < 1:
        raise RegistryError(f"AUTORL_DB_CONNECTIONS={raw!r}: must be ≥ 1")
    return value


class ShortLivedPool(sa.pool.NullPool):
    """A pool that keeps no idle connection: each checkout opens one, each check-in closes it, and at
    most ``size`` are open at once (the others wait up to ``timeout`` s). For a worker behind the gRPC
    storage proxy (:func:`set_pool_mode`): its own writes are rare, so it holds no connection at rest."""

    def __init__(
        self, creator: Any, pool_size: int = CONNECTIONS_PER_PROCESS, timeout: float = 120.0, **kwargs: Any
    ) -> None:
        super().__init__(creator, **kwargs)
        self._size, self._timeout = pool_size, timeout
        self._open = 0
        self._cond = threading.Condition()

    def _do_get(self) -> Any:
        with self._cond:
            if not self._cond.wait_for(lambda: self._open < self._size, timeout=self._timeout):
                raise sa.exc.TimeoutError(
                    f"no database connection free within {self._timeout:g} s ({self._size} in use)"
                )
            self._open += 1
        try:
            return super()._do_get()
        except BaseException:
            self._release()
            raise

    def _do_return_conn(self, record: Any) -> None:
        try:
            super()._do_return_conn(record)
        finally:
            self._release()

    def _release(self) -> None:
        with self._cond:
            self._open = max(0, self._open - 1)
            self._cond.notify()

    def status(self) -> str:
        return f"ShortLivedPool: {self._open} of {self._size} open"

    def recreate(self) -> ShortLivedPool:
        return self.__class__(
            self._creator,
            pool_size=self._size,
            timeout=self._timeout,
            recycle=self._recycle,
            echo=self.echo,
            logging_name=self._orig_logging_name,
            reset_on_return=self._reset_on_return,
            pre_ping=self._pre_ping,
            _dispatch=self.dispatch,
            dialect=self._dialect,
        )


_pool_mode = "pooled"


def set_pool_mode(mode: str) -> None:
    """``pooled`` (default): the process keeps up to :func:`connections` connections open; ``short-lived``:
    it opens one per use and closes it after (:class:`ShortLivedPool`; a worker behind the gRPC storage
    proxy, whose Optuna calls hold no connection of its own). Pools created afterwards use it."""
    global _pool_mode
    if mode not in ("pooled", "short-lived"):
        raise ValueError(f"pool mode {mode!r}: expected 'pooled' or 'short-lived'")
    _pool_mode = mode


_POOLS: dict[tuple[int, str], sa.Engine] = {}
"""The process's engine per server URL, keyed by (pid, URL): a forked child starts its own."""
_POOLS_LOCK = threading.Lock()


APPLICATION_NAME = "autorl pid {pid}"
"""PostgreSQL's ``application_name`` of every connection autorl opens: ``pg_stat_activity`` then
tells which process holds which connection (``benchmarks/workers.py`` counts them so)."""


def server_engine_kwargs(url: str) -> dict[str, Any]:
    """The settings of a process's server engine (:func:`create_engine`): a pool of :func:`connections`
    connections and no overflow, a wait of :data:`POOL_WAIT_S` for a free one, pre-ping (the pool
    survives a server restart), the connect timeout (:func:`connect_timeout`; libpq and the MySQL
    drivers take whole seconds) and, on PostgreSQL, :data:`APPLICATION_NAME`."""
    connect_args: dict[str, Any] = {"connect_timeout": max(1, math.ceil(connect_timeout()))}
    u = sa.make_url(url)
    if u.get_backend_name() == "postgresql":
        connect_args["application_name"] = APPLICATION_NAME.format(pid=os.getpid())
        with contextlib.suppress(Exception):  # an unknown driver fails later, with its own message
            if u.get_dialect().driver == "psycopg":
                # no server-side prepared statements (psycopg 3 prepares a query run 5 times): they are
                # session state that PgBouncer's transaction pooling breaks ("prepared statement does not exist")
                connect_args["prepare_threshold"] = None
    return {
        "pool_size": connections(),
        "max_overflow": 0,
        "pool_timeout": POOL_WAIT_S,
        "pool_pre_ping": True,
        "connect_args": connect_args,
    }


def _sa_engine(u: sa.URL, kwargs: dict[str, Any]) -> sa.Engine:
    """``sqlalchemy.create_engine``; a missing driver or a bad argument as one :class:`RegistryError`."""
    try:
        return sa.create_engine(u, **kwargs)
    except (sa.exc.ArgumentError, sa.exc.NoSuchModuleError, ImportError) as exc:
        raise RegistryError(f"storage: cannot open {u.render_as_string(hide_password=True)} ({exc})") from None


def _process_engine(url: str) -> sa.Engine:
    """The one engine of this process for server ``url``: a ``QueuePool`` of :func:`connections`
    connections and no overflow, pre-ping, the connect timeout, reconnects retried."""
    key = (os.getpid(), url)
    with _POOLS_LOCK:
        engine = _POOLS.get(key)
        if engine is None:
            u = sa.make_url(url)
            kwargs = server_engine_kwargs(url)
            if _pool_mode == "short-lived":
                del kwargs["max_overflow"], kwargs["pool_pre_ping"]  # a fresh connection needs no ping
                kwargs["poolclass"] = ShortLivedPool
            engine = _sa_engine(u, kwargs)
            retry_reconnects(engine)
            _POOLS[key] = engine
        return engine


def shares_pool(engine: sa.Engine) -> bool:
    """Whether ``engine`` draws on one of the process's budgeted pools (then never ``dispose()`` it)."""
    with _POOLS_LOCK:
        return any(e.pool is engine.pool for (pid, _u), e in _POOLS.items() if pid == os.getpid())


def adopt_pool(engine: sa.Engine) -> None:
    """Make an engine created with ``pool=`` one of the process's pools (Optuna's storage engine)
    usable: its dialect is initialised now. SQLAlchemy initialises a dialect on its pool's first new
    connection, and a shared pool may never open one for it."""
    if engine.dialect.name == "sqlite" or getattr(engine.dialect, "server_version_info", 1) is not None:
        return
    with engine.connect() as conn:
        engine.dialect.initialize(conn)
        conn.rollback()


def release_engine(engine: sa.Engine) -> None:
    """Done with ``engine``: a SQLite engine is disposed; one on the process's budgeted pool is left as it
    is (the pool and its idle connections stay for the process's other users: :func:`close_pools`).
    ``dispose()`` would be wrong there: it closes the idle connections, and ``dispose(close=False)``
    gives the engine a new pool of its own, leaving the old one's connections open until collected."""
    if not shares_pool(engine):
        engine.dispose()


def close_pools(url: str | None = None) -> None:
    """Close this process's pooled server connections (of ``url``, or all) and forget the pools;
    engines still holding one reconnect on their next use."""
    with _POOLS_LOCK:
        keys = [k for k in _POOLS if k[0] == os.getpid() and (url is None or k[1] == url)]
        engines = [_POOLS.pop(k) for k in keys]
    for engine in engines:
        engine.dispose()


# -- engines --------------------------------------------------------------------------------
def engine_kwargs_for(url: str) -> dict[str, Any]:
    """Engine settings measured in DESIGN.md §5: SQLite timeout 60 s (a lock wait: the file is
    local); for servers the process's budgeted pool (:func:`connections`; it carries pre-ping and
    the connect timeout, :func:`connect_timeout`). Optuna's ``RDBStorage`` takes these."""
    backend = sa.make_url(url).get_backend_name()
    if backend == "sqlite":
        return {"connect_args": {"timeout": SQLITE_CONNECT_TIMEOUT_S}}
    return {"pool": _process_engine(url).pool}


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


def sqlite_file(url: str) -> Path | None:
    """The database file of a ``sqlite:///…`` URL (None for other backends or a non-URL)."""
    try:
        u = sa.make_url(url)
    except (sa.exc.ArgumentError, ValueError):
        return None
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:":
        return None
    return Path(u.database).expanduser()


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
    """A SQLAlchemy engine for ``url`` with the DESIGN.md §5 settings: on SQLite a new engine (WAL);
    on a server the process's one engine for ``url`` (its budgeted pool: :func:`connections`).
    Give it back with :func:`release_engine`, never ``dispose()``.

    Raises:
        RegistryError: the URL is refused by :func:`check_url` or names a missing driver.
    """
    u = check_url(url)
    if u.get_backend_name() != "sqlite":
        return _process_engine(url)
    engine = _sa_engine(u, engine_kwargs_for(url))
    event.listen(engine, "connect", _set_sqlite_pragmas)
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


# -- the Optuna storage's settings -----------------------------------------------------------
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
