"""Database plumbing shared by every stage: engines, retries, and the one Optuna storage factory.

Lives at the bottom of the house (imports only the stdlib, SQLAlchemy, Optuna and
:mod:`autorl.errors`), so that the registry (:mod:`autorl.latent`), the study runner and the
reports open their databases the same way. It owns:

* :func:`create_engine` — a SQLAlchemy engine (SQLite or PostgreSQL) with the settings below,
  after :func:`check_url` has refused URLs that cannot be shared; on a server, the process's one
  engine for that URL, whose pool every other engine of the process shares (the connection
  budget, :func:`connections`), released with :func:`release_engine`, not ``dispose()``;
* :class:`HeartbeatSettings` — the trial heartbeat settings the Optuna storage takes (the storage
  itself, ``RetryingRDBStorage`` and ``open_optuna_storage``, lives in :mod:`autorl._optuna_compat`:
  it overrides private Optuna methods, and only that package may touch those);
* :func:`retrying`, :func:`insert_ignore` and :func:`root_cause` — race-safe creation and
  inserts, and the error that really happened;
* :func:`is_transient` and :func:`retry_transient` — which errors a database blip (dropped
  connection, server restart, SQLite lock) raises, and retrying them with backoff for up to
  :data:`TRANSIENT_RETRY_SECONDS` (``RetryingRDBStorage`` applies that to every Optuna
  storage call a running trial makes, its heartbeat included);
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

"""

from __future__ import annotations

from autorl._db._engines import (
    APPLICATION_NAME,
    CONNECTIONS_PER_PROCESS,
    POOL_WAIT_S,
    SQLITE_BUSY_TIMEOUT_MS,
    SQLITE_CONNECT_TIMEOUT_S,
    HeartbeatSettings,
    ShortLivedPool,
    adopt_pool,
    check_url,
    close_pools,
    connections,
    create_engine,
    db_now,
    engine_kwargs_for,
    insert_ignore,
    read_db_now,
    release_engine,
    retry_reconnects,
    server_engine_kwargs,
    set_connections,
    set_pool_mode,
    shares_pool,
    sqlite_file,
)
from autorl._db._retry import (
    CONNECT_TIMEOUT_S,
    TRANSIENT_RETRY_SECONDS,
    connect_timeout,
    describe_error,
    is_transient,
    retry_seconds,
    retry_transient,
    retrying,
    root_cause,
    set_connect_timeout,
)

__all__ = [
    "APPLICATION_NAME",
    "CONNECTIONS_PER_PROCESS",
    "CONNECT_TIMEOUT_S",
    "POOL_WAIT_S",
    "SQLITE_BUSY_TIMEOUT_MS",
    "SQLITE_CONNECT_TIMEOUT_S",
    "TRANSIENT_RETRY_SECONDS",
    "HeartbeatSettings",
    "ShortLivedPool",
    "adopt_pool",
    "check_url",
    "close_pools",
    "connect_timeout",
    "connections",
    "create_engine",
    "db_now",
    "describe_error",
    "engine_kwargs_for",
    "insert_ignore",
    "is_transient",
    "read_db_now",
    "release_engine",
    "retry_reconnects",
    "retry_seconds",
    "retry_transient",
    "retrying",
    "root_cause",
    "server_engine_kwargs",
    "set_connect_timeout",
    "set_connections",
    "set_pool_mode",
    "shares_pool",
    "sqlite_file",
]
