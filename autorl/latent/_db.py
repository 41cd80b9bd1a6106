"""The registry's own tables (SQLAlchemy Core; SQLite and PostgreSQL).

Two tables live in the same database as the Optuna storage (prefix ``autorl_``):

``autorl_cvae_artifacts``
    one row per CVAE key: ``status`` (training | ready | failed), a ``generation`` counter that
    every claim or takeover increments, the ``owner`` and its ``lease_expires``, the build's
    progress, the count of failed builds, and once ready the Optuna ``artifact_id``, the
    payload's sha256 ``checksum``, the training cost and ``last_used_at`` (when a consumer last
    loaded it; gc keeps recently used artifacts). Every time column holds epoch seconds of the
    *database's* clock (:func:`autorl._db.db_now`), never a client's.
``autorl_cvae_uses``
    one row per (key, consumer): which trial (or other consumer) used which CVAE, whether it
    was reused, and the seconds the reuse saved. Keyed so that a retried trial never
    double-counts.

The engines, retries and the Optuna storage factory live in :mod:`autorl._db` (DESIGN.md §5:
concurrent creation on a fresh database crashes, so :func:`ensure_tables` retries and treats
"already exists" as success).

**Migrations.** Columns added after a table may already exist are added by
:func:`ensure_tables` with ``ALTER TABLE … ADD COLUMN`` when missing (:data:`ADDED_COLUMNS`;
nullable, so old rows stay valid; a concurrent "duplicate column" counts as success).
"""

from __future__ import annotations

import sqlalchemy as sa

from autorl._db import retrying

__all__ = [
    "ADDED_COLUMNS",
    "ARTIFACTS_TABLE",
    "METADATA",
    "USES_TABLE",
    "artifacts_table",
    "ensure_tables",
    "uses_table",
]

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
    sa.Column("last_used_at", sa.Float(precision=53), nullable=True),
)

ADDED_COLUMNS: dict[str, tuple[str, ...]] = {ARTIFACTS_TABLE: ("last_used_at",)}
"""Columns newer than their table: added to existing tables by :func:`ensure_tables`."""

uses_table = sa.Table(
    USES_TABLE,
    METADATA,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("consumer", sa.String(300), primary_key=True),
    sa.Column("reused", sa.Boolean, nullable=False),
    sa.Column("seconds_saved", sa.Float(precision=53), nullable=False),
    sa.Column("created_at", sa.Float(precision=53), nullable=False),
)


def _missing_columns(engine: sa.Engine) -> list[sa.Column[object]]:
    insp = sa.inspect(engine)
    missing = []
    for table_name, names in ADDED_COLUMNS.items():
        have = {c["name"] for c in insp.get_columns(table_name)}
        table = METADATA.tables[table_name]
        missing += [table.c[n] for n in names if n not in have]
    return missing


def _add_missing_columns(engine: sa.Engine) -> None:
    """``ALTER TABLE … ADD COLUMN`` for each :data:`ADDED_COLUMNS` entry an existing table lacks."""
    for column in _missing_columns(engine):
        ddl = f"ALTER TABLE {column.table.name} ADD COLUMN {column.name} {column.type.compile(engine.dialect)}"
        try:
            with engine.begin() as conn:
                conn.execute(sa.text(ddl))
        except sa.exc.SQLAlchemyError as exc:
            text = str(exc).lower()
            if "duplicate column" in text or "already exists" in text:
                continue  # another process added it first
            raise


def ensure_tables(engine: sa.Engine) -> None:
    """Create the registry tables if missing and add newer columns to old ones; safe when many
    processes do it at once."""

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
    retrying("adding new columns to the CVAE registry tables", lambda: _add_missing_columns(engine))
