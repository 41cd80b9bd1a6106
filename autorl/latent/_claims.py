"""The claim/lease protocol on ``autorl_cvae_artifacts``: one SQL statement per step.

This is the design prototyped for DESIGN.md §3 (it held on SQLite and PostgreSQL with 8
processes on one key, a SIGKILLed builder, and a builder frozen past its lease). Every
state change is a single conditional statement whose row count says whether this caller won:

=============  ===========================================================================
claim          ``INSERT … ON CONFLICT DO NOTHING`` (status training, generation 1)
take over      ``UPDATE … SET generation = generation + 1 WHERE generation = :seen AND
               (status = 'failed' OR (status = 'training' AND lease_expires < NOW))``
renew          ``UPDATE … SET lease_expires = NOW + :lease WHERE <mine>``
publish        ``UPDATE … SET status = 'ready' WHERE <mine>``
fail           ``UPDATE … SET status = 'failed', failures = failures + 1 WHERE <mine>``
touch          ``UPDATE … SET last_used_at = NOW WHERE generation = :seen AND status = 'ready'``
drop           ``DELETE … WHERE generation = :seen AND status = :seen_status`` (gc adds: no
               live lease, not used for ``:age`` seconds, no recorded use)
record use     ``INSERT … ON CONFLICT DO NOTHING`` on (key, consumer)
=============  ===========================================================================

``<mine>`` is ``generation = :mine AND owner = :me AND status = 'training'``: the owner token
is fresh per claim, so a row deleted and claimed again (generation back to 1) cannot be
mistaken for the old claim.

``NOW`` is the database's clock (:func:`autorl._db.db_now`), evaluated inside the statement:
every time in these tables — lease expiry, heartbeat, created/updated/ready/used — is the
database server's epoch seconds, so a worker whose clock is off, or in another time zone,
can neither take over a live lease nor keep a dead one alive. Reads return the database's
``NOW`` alongside the row (``db_now``) for decisions made in Python.

Nothing here knows about torch, Optuna or the payload; :mod:`autorl.latent._registry`
orchestrates.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import sqlalchemy as sa

from autorl._db import db_now, insert_ignore, is_transient, retry_transient, root_cause
from autorl.errors import RegistryError
from autorl.latent._db import artifacts_table, uses_table
from autorl.latent._results import RegistryUse

__all__ = [
    "FAILED",
    "READY",
    "TRAINING",
    "Lease",
    "LeaseLost",
    "claim",
    "drop_row",
    "forget_use",
    "mark_failed",
    "publish_ready",
    "read_row",
    "read_rows",
    "record_use",
    "take_over",
    "touch_ready",
    "uses_by_key",
]

_log = logging.getLogger("autorl.latent.registry")

TRAINING, READY, FAILED = "training", "ready", "failed"

_t = artifacts_table


def _now(engine: sa.Engine) -> sa.ColumnElement[float]:
    return db_now(engine)


def read_row(engine: sa.Engine, key: str) -> dict[str, Any] | None:
    """The row of ``key`` plus ``db_now`` (the database's clock when it was read), or None."""
    with engine.connect() as conn:
        m = conn.execute(sa.select(_t, _now(engine).label("db_now")).where(_t.c.key == key)).mappings().first()
    return dict(m) if m is not None else None


def read_rows(engine: sa.Engine, *, status: str | None = None) -> list[dict[str, Any]]:
    """Every row (newest first), each with ``db_now`` (the database's clock when they were read)."""
    stmt = sa.select(_t, _now(engine).label("db_now")).order_by(_t.c.created_at.desc())
    if status is not None:
        stmt = stmt.where(_t.c.status == status)
    with engine.connect() as conn:
        return [dict(m) for m in conn.execute(stmt).mappings()]


def _lease(engine: sa.Engine, lease_seconds: float) -> dict[str, Any]:
    now = _now(engine)
    return {"lease_expires": now + float(lease_seconds), "heartbeat_at": now, "updated_at": now}


def claim(engine: sa.Engine, values: dict[str, Any], *, lease_seconds: float) -> bool:
    """Insert a fresh ``training`` row (generation 1) leased for ``lease_seconds`` of database
    time; True when this caller's insert won."""
    return insert_ignore(engine, _t, {**values, **_lease(engine, lease_seconds), "created_at": _now(engine)})


def take_over(engine: sa.Engine, row: dict[str, Any], *, values: dict[str, Any], lease_seconds: float) -> bool:
    """Bump the generation of a failed or lease-expired (by the database's clock) build; True when
    this caller won."""
    with engine.begin() as conn:
        res = conn.execute(
            sa.update(_t)
            .where(
                _t.c.key == row["key"],
                _t.c.generation == row["generation"],
                sa.or_(
                    _t.c.status == FAILED,
                    sa.and_(_t.c.status == TRAINING, sa.func.coalesce(_t.c.lease_expires, 0.0) < _now(engine)),
                ),
            )
            .values(generation=_t.c.generation + 1, status=TRAINING, **values, **_lease(engine, lease_seconds))
        )
    return bool(res.rowcount == 1)


def _mine(key: str, generation: int, owner: str) -> Any:
    # The owner (host:pid:uuid, fresh per claim) guards against ABA: if the row is deleted
    # (``registry rm``/gc) and claimed again, the generation restarts at 1, the owner does not.
    return sa.and_(_t.c.key == key, _t.c.generation == generation, _t.c.owner == owner, _t.c.status == TRAINING)


def publish_ready(engine: sa.Engine, key: str, generation: int, owner: str, values: dict[str, Any]) -> bool:
    """Turn this claim's build ready (``ready_at``/``last_used_at`` = database time); False when
    the claim is stale (refused)."""
    now = _now(engine)
    with engine.begin() as conn:
        res = conn.execute(
            sa.update(_t)
            .where(_mine(key, generation, owner))
            .values(status=READY, **values, ready_at=now, updated_at=now, last_used_at=now)
        )
    return bool(res.rowcount == 1)


def mark_failed(engine: sa.Engine, key: str, generation: int, owner: str, message: str, *, count: bool) -> None:
    """Record this claim's build as failed (``count``: add one to the failure count)."""

    def mark() -> None:
        with engine.begin() as conn:
            conn.execute(
                sa.update(_t)
                .where(_mine(key, generation, owner))
                .values(
                    status=FAILED,
                    failures=_t.c.failures + (1 if count else 0),
                    last_error=message[:2000],
                    lease_expires=None,
                    updated_at=_now(engine),
                )
            )

    try:  # idempotent: a retry after a lost commit finds the row no longer <mine>
        retry_transient(f"CVAE {key[:12]}: recording the failed build", mark)
    except Exception as exc:  # the lease expires anyway; keep the caller's real error
        _log.warning("CVAE %s: could not record the failed build (%s)", key[:12], root_cause(exc))


def touch_ready(engine: sa.Engine, row: dict[str, Any]) -> bool:
    """Record (database time) that the ready artifact of ``row`` is about to be loaded; False
    when the row changed or went (deleted by gc/rm, or rebuilt) since it was read.

    Called *before* the payload is read, so that a gc deciding at the same moment sees the use
    (its ``DELETE`` requires ``last_used_at`` older than its minimum age) or has already
    deleted the row (then this returns False and the caller re-reads).
    """
    with engine.begin() as conn:
        res = conn.execute(
            sa.update(_t)
            .where(_t.c.key == row["key"], _t.c.generation == row["generation"], _t.c.status == READY)
            .where(_t.c.artifact_id == row["artifact_id"])
            .values(last_used_at=_now(engine))
        )
    return bool(res.rowcount == 1)


def drop_row(engine: sa.Engine, row: dict[str, Any], *, idle_seconds: float | None = None) -> bool:
    """Delete a row and its uses, only if it is unchanged since ``row`` was read.

    With ``idle_seconds`` (gc), only if moreover, by the database's clock, its lease (if any)
    expired and it was not used (``last_used_at``) in the last ``idle_seconds``, and — for a
    ready artifact — no use of it is recorded: conditions checked in the ``DELETE`` itself,
    so a consumer that recorded its use after gc read the row keeps it.
    """
    key = str(row["key"])
    cond = [_t.c.key == key, _t.c.generation == row["generation"], _t.c.status == row["status"]]
    if idle_seconds is not None:
        cutoff = _now(engine) - float(idle_seconds)
        cond += [
            sa.or_(_t.c.lease_expires.is_(None), _t.c.lease_expires < cutoff),
            sa.or_(_t.c.last_used_at.is_(None), _t.c.last_used_at < cutoff),
        ]
        if row["status"] == READY:
            cond.append(~sa.exists().where(uses_table.c.key == key))
    with engine.begin() as conn:
        res = conn.execute(sa.delete(_t).where(*cond))
        if res.rowcount != 1:
            return False
        conn.execute(sa.delete(uses_table).where(uses_table.c.key == key))
    return True


def record_use(engine: sa.Engine, key: str, consumer: str, *, reused: bool, seconds_saved: float) -> bool:
    """One row per (key, consumer); False when the pair was already recorded (a retry)."""
    return insert_ignore(
        engine,
        uses_table,
        {
            "key": key,
            "consumer": consumer,
            "reused": bool(reused),
            "seconds_saved": float(seconds_saved) if reused else 0.0,
            "created_at": _now(engine),
        },
    )


def forget_use(engine: sa.Engine, key: str, consumer: str) -> None:
    """Remove the use just recorded by a consumer whose load then failed."""
    with engine.begin() as conn:
        conn.execute(sa.delete(uses_table).where(uses_table.c.key == key, uses_table.c.consumer == consumer))


def uses_by_key(engine: sa.Engine, key: str | None = None) -> dict[str, tuple[RegistryUse, ...]]:
    u = uses_table
    stmt = sa.select(u).order_by(u.c.created_at)
    if key is not None:
        stmt = stmt.where(u.c.key == key)
    out: dict[str, list[RegistryUse]] = {}
    with engine.connect() as conn:
        for m in conn.execute(stmt).mappings():
            out.setdefault(str(m["key"]), []).append(
                RegistryUse(
                    consumer=str(m["consumer"]),
                    reused=bool(m["reused"]),
                    seconds_saved=float(m["seconds_saved"]),
                    created_at=float(m["created_at"]),
                )
            )
    return {k: tuple(v) for k, v in out.items()}


class LeaseLost(RegistryError):
    """Raised inside training when another worker took the build over."""


class Lease:
    """Keeps one build's lease alive from a daemon thread.

    The trainer's step callback (:meth:`callback`) raises :class:`LeaseLost` once a renewal
    finds the generation moved on, so a builder that was frozen past its lease stops instead
    of finishing a build it may no longer publish.
    """

    def __init__(
        self, engine: sa.Engine, key: str, generation: int, owner: str, *, seconds: float, every: float
    ) -> None:
        self._engine = engine
        self.key = key
        self.generation = generation
        self.owner = owner
        self._seconds = seconds
        self._every = every
        self.progress = 0
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"cvae-lease-{key[:8]}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=10)

    def renew(self, *, retry_seconds: float | None = None) -> bool:
        """Extend the lease now (to the database's clock + the lease); False once the generation
        has moved on (lease lost). Idempotent, so transient errors are retried for
        ``retry_seconds`` (default: the lease; a blip longer than that lets someone take over
        anyway, so the renewal thread need not try longer)."""

        def once() -> int:
            now = db_now(self._engine)
            with self._engine.begin() as conn:
                res = conn.execute(
                    sa.update(_t)
                    .where(_mine(self.key, self.generation, self.owner))
                    .values(
                        lease_expires=now + self._seconds,
                        heartbeat_at=now,
                        progress_steps=int(self.progress),
                        updated_at=now,
                    )
                )
            return int(res.rowcount)

        seconds = self._seconds if retry_seconds is None else retry_seconds
        if retry_transient(f"CVAE {self.key[:12]}: renewing the lease", once, seconds=seconds) != 1:
            self.lost.set()
            return False
        return True

    def _run(self) -> None:
        warned = False
        while not self._stop.wait(self._every):
            try:
                if not self.renew():
                    _log.warning(
                        "CVAE %s: lease lost (generation %d was taken over by another worker); stopping this build",
                        self.key[:12],
                        self.generation,
                    )
                    return
                warned = False
            except Exception as exc:  # keep trying; the publish guard is the safety net
                if not warned:
                    what = "database unavailable" if is_transient(exc) else "failed"
                    _log.warning("CVAE %s: lease renewal %s (%s); retrying", self.key[:12], what, root_cause(exc))
                    warned = True

    def callback(self, step: int, _loss: float) -> None:
        self.progress = step
        if self.lost.is_set():
            raise LeaseLost(f"CVAE {self.key[:12]}: lease lost at step {step}")
