"""The registry's tables and database plumbing (SQLAlchemy Core; SQLite and PostgreSQL).

Two tables live in the same database as the Optuna storage (prefix ``autorl_``):

``autorl_cvae_artifacts``
    one row per CVAE key: ``status`` (training | ready | failed), a ``generation`` counter that
    every claim or takeover increments, the ``owner`` and its ``lease_expires`` (epoch
    seconds, client clock), the build's progress, the count of failed builds, and once ready
    the Optuna ``artifact_id``, the payload's sha256 ``checksum`` and the training cost.
``autorl_cvae_uses``
    one row per (key, consumer): which trial (or other consumer) used which CVAE, whether it
    was reused, and the seconds the reuse saved. Keyed so that a retried trial never
    double-counts.

DESIGN.md §5 measured that processes creating tables or studies at the same moment on a
fresh database crash (SQLite and PostgreSQL alike), and that Optuna sometimes turns storage
errors into ``UnboundLocalError`` or ``AssertionError("Should not reach.")``. Creation here
therefore retries with jitter, treats "already exists"/duplicate errors as success, and
reports the root cause when it finally gives up.
"""

from __future__ import annotations

import contextlib
import logging
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.dialects import postgresql, sqlite

from autorl.errors import RegistryError

__all__ = [
    "ARTIFACTS_TABLE",
    "METADATA",
    "USES_TABLE",
    "artifacts_table",
    "create_engine",
    "create_optuna_storage",
    "engine_kwargs_for",
    "ensure_tables",
    "insert_ignore",
    "retrying",
    "root_cause",
    "uses_table",
]

_log = logging.getLogger("autorl.latent.registry")
T = TypeVar("T")

ARTIFACTS_TABLE = "autorl_cvae_artifacts"
USES_TABLE = "autorl_cvae_uses"

METADATA = sa.MetaData()

artifacts_table = sa.Table(
    ARTIFACTS_TABLE,
    METADATA,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("status", sa.String(16), nullable=False),
    sa.Column("generation", sa.Integer, nullable=False),
    sa.Column("owner", sa.String(200), nullable=True),
    sa.Column("lease_expires", sa.Float(precision=53), nullable=True),
    sa.Column("heartbeat_at", sa.Float(precision=53), nullable=True),
    sa.Column("progress_steps", sa.Integer, nullable=False, default=0),
    sa.Column("step_limit", sa.Integer, nullable=True),
    sa.Column("failures", sa.Integer, nullable=False, default=0),
    sa.Column("last_error", sa.Text, nullable=True),
    sa.Column("artifact_id", sa.String(64), nullable=True),
    sa.Column("checksum", sa.String(64), nullable=True),
    sa.Column("size_bytes", sa.BigInteger, nullable=True),
    sa.Column("store", sa.String(500), nullable=True),
    sa.Column("task", sa.String(100), nullable=True),
    sa.Column("source_key", sa.String(200), nullable=True),
    sa.Column("key_json", sa.Text, nullable=True),
    sa.Column("summary_json", sa.Text, nullable=True),
    sa.Column("steps", sa.Integer, nullable=True),
    sa.Column("seconds", sa.Float(precision=53), nullable=True),
    sa.Column("stop_reason", sa.String(16), nullable=True),
    sa.Column("final_recon_loss", sa.Float(precision=53), nullable=True),
    sa.Column("created_at", sa.Float(precision=53), nullable=False),
    sa.Column("updated_at", sa.Float(precision=53), nullable=False),
    sa.Column("ready_at", sa.Float(precision=53), nullable=True),
)

uses_table = sa.Table(
    USES_TABLE,
    METADATA,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("consumer", sa.String(300), primary_key=True),
    sa.Column("reused", sa.Boolean, nullable=False),
    sa.Column("seconds_saved", sa.Float(precision=53), nullable=False),
    sa.Column("created_at", sa.Float(precision=53), nullable=False),
)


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
    cause.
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


def engine_kwargs_for(url: str) -> dict[str, Any]:
    """Engine settings measured in DESIGN.md §5: SQLite timeout 60 s; pre-ping for servers."""
    backend = sa.make_url(url).get_backend_name()
    if backend == "sqlite":
        return {"connect_args": {"timeout": 60}}
    return {"pool_pre_ping": True}


def _check_url(url: str) -> sa.URL:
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
        Path(db).expanduser().parent.mkdir(parents=True, exist_ok=True)
    return u


def _set_sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cur = dbapi_connection.cursor()
    try:
        cur.execute("PRAGMA busy_timeout = 60000")
        # WAL is an optimisation (persistent per file); a busy database keeps its mode
        with contextlib.suppress(Exception):
            cur.execute("PRAGMA journal_mode = WAL")
    finally:
        cur.close()


def create_engine(url: str) -> sa.Engine:
    """A SQLAlchemy engine for ``url`` with the DESIGN.md §5 settings (WAL on SQLite)."""
    u = _check_url(url)
    try:
        engine = sa.create_engine(u, **engine_kwargs_for(url))
    except (sa.exc.ArgumentError, sa.exc.NoSuchModuleError, ImportError) as exc:
        raise RegistryError(f"storage: cannot open {u.render_as_string(hide_password=True)} ({exc})") from None
    if u.get_backend_name() == "sqlite":
        event.listen(engine, "connect", _set_sqlite_pragmas)
    return engine


def ensure_tables(engine: sa.Engine) -> None:
    """Create the registry tables if missing; safe when many processes do it at once."""

    def create() -> None:
        try:
            METADATA.create_all(engine, checkfirst=True)
        except sa.exc.SQLAlchemyError as exc:
            text = str(exc).lower()
            if "already exists" in text or "duplicate" in text or "unique" in text:
                # another process won the race; make sure the tables are really there
                names = set(sa.inspect(engine).get_table_names())
                if {ARTIFACTS_TABLE, USES_TABLE} <= names:
                    return
            raise

    retrying("creating the CVAE registry tables", create)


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


def create_optuna_storage(url: str) -> Any:
    """An Optuna ``RDBStorage`` on ``url`` with the §5 engine settings, created with retries."""
    import optuna

    _check_url(url)
    return retrying(
        "opening the Optuna storage",
        lambda: optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs_for(url)),
    )
