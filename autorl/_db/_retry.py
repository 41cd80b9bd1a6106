"""What goes wrong with a database and how long autorl waits: root causes, retries, blips, the connect timeout.

Part of :mod:`autorl._db` (its docstring has the settings and why); import from there.
"""

from __future__ import annotations

import logging
import os
import random
import sqlite3
import time
from collections.abc import Callable
from typing import TypeVar

import sqlalchemy as sa

from autorl._redact import redact_text
from autorl.errors import ConfigError, RegistryError

_log = logging.getLogger("autorl.db")
T = TypeVar("T")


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


def describe_error(exc: BaseException) -> str:
    """``Type: first line`` of the error that really happened (:func:`root_cause`), URL passwords masked."""
    cause = root_cause(exc)
    text = str(cause).strip().splitlines()
    first = redact_text(text[0]) if text else ""  # a driver's message may quote the URL
    return f"{type(cause).__name__}: {first}" if first else type(cause).__name__


def retrying(what: str, fn: Callable[[], T], *, attempts: int = 8, base_delay: float = 0.05) -> T:
    """Call ``fn`` until it succeeds, retrying storage races with jittered exponential backoff.

    Retries SQLAlchemy/DB-API errors and the ``UnboundLocalError`` / ``AssertionError`` that
    Optuna raises in place of them; gives up with a :class:`RegistryError` naming the root
    cause. A database that is unavailable (:func:`is_transient`: "too many clients", a restart)
    is waited for beyond ``attempts``, for up to :func:`retry_seconds`. A :class:`RegistryError`
    from ``fn`` and programming errors (``TypeError``, ``AttributeError``, ``NameError``)
    propagate at once.
    """
    last: BaseException | None = None
    deadline = time.monotonic() + retry_seconds()
    attempt = 0
    while True:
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
        attempt += 1
        waiting = is_transient(last) and time.monotonic() < deadline
        if attempt >= attempts and not waiting:
            break
        _log.debug("%s: attempt %d failed (%s); retrying", what, attempt, describe_error(last))
        time.sleep(min(2.0, base_delay * (2 ** min(attempt - 1, 10))) * (0.5 + random.random()))
    raise RegistryError(f"{what} failed after {attempt} attempts: {describe_error(last)}") from last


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
        code_of = getattr(e, "code", None)
        if type(e).__module__.split(".")[0] == "grpc" and callable(code_of):
            # the gRPC storage proxy restarting or overloaded (grpc.RpcError); nothing else of gRPC's
            return getattr(code_of(), "name", "") in ("UNAVAILABLE", "DEADLINE_EXCEEDED", "RESOURCE_EXHAUSTED")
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
                _log.warning("%s: still failing after %.0f s (%s); giving up", what, budget, describe_error(exc))
                raise
            if attempt == 1:
                _log.warning(
                    "%s: database unavailable (%s); retrying for up to %.0f s", what, describe_error(exc), budget
                )
            else:
                _log.debug("%s: attempt %d failed (%s)", what, attempt, describe_error(exc))
            time.sleep(min(left, delay * (0.5 + random.random())))
            delay = min(max_delay, delay * 2)
