"""The claim/lease protocol on ``autorl_cvae_artifacts``: one SQL statement per step.

This is the design prototyped for DESIGN.md §3 (it held on SQLite and PostgreSQL with 8
processes on one key, a SIGKILLed builder, and a builder frozen past its lease). Every
state change is a single conditional statement whose row count says whether this caller won:

=============  ===========================================================================
claim          ``INSERT … ON CONFLICT DO NOTHING`` (status training, generation 1)
take over      ``UPDATE … SET generation = generation + 1 WHERE generation = :seen AND
               (status = 'failed' OR (status = 'training' AND lease_expires < :now))``
renew          ``UPDATE … SET lease_expires = :t WHERE <mine>``
publish        ``UPDATE … SET status = 'ready' WHERE <mine>``
fail           ``UPDATE … SET status = 'failed', failures = failures + 1 WHERE <mine>``
drop           ``DELETE … WHERE generation = :seen AND status = :seen_status``
record use     ``INSERT … ON CONFLICT DO NOTHING`` on (key, consumer)
=============  ===========================================================================

``<mine>`` is ``generation = :mine AND owner = :me AND status = 'training'``: the owner token
is fresh per claim, so a row deleted and claimed again (generation back to 1) cannot be
mistaken for the old claim.

Nothing here knows about torch, Optuna or the payload; :mod:`autorl.latent._registry`
orchestrates.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import sqlalchemy as sa

from autorl._db import insert_ignore, root_cause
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
    "mark_failed",
    "publish_ready",
    "read_row",
    "read_rows",
    "record_use",
    "take_over",
    "uses_by_key",
]

_log = logging.getLogger("autorl.latent.registry")

TRAINING, READY, FAILED = "training", "ready", "failed"

_t = artifacts_table


def read_row(engine: sa.Engine, key: str) -> dict[str, Any] | None:
    with engine.connect() as conn:
        m = conn.execute(sa.select(_t).where(_t.c.key == key)).mappings().first()
    return dict(m) if m is not None else None


def read_rows(engine: sa.Engine, *, status: str | None = None) -> list[dict[str, Any]]:
    stmt = sa.select(_t).order_by(_t.c.created_at.desc())
    if status is not None:
        stmt = stmt.where(_t.c.status == status)
    with engine.connect() as conn:
        return [dict(m) for m in conn.execute(stmt).mappings()]


def claim(engine: sa.Engine, values: dict[str, Any]) -> bool:
    """Insert a fresh ``training`` row (generation 1); True when this caller's insert won."""
    return insert_ignore(engine, _t, values)


def take_over(engine: sa.Engine, row: dict[str, Any], *, values: dict[str, Any], now: float) -> bool:
    """Bump the generation of a failed or lease-expired build; True when this caller won."""
    with engine.begin() as conn:
        res = conn.execute(
            sa.update(_t)
            .where(
                _t.c.key == row["key"],
                _t.c.generation == row["generation"],
                sa.or_(_t.c.status == FAILED, sa.and_(_t.c.status == TRAINING, _t.c.lease_expires < now)),
            )
            .values(generation=_t.c.generation + 1, status=TRAINING, **values)
        )
    return bool(res.rowcount == 1)


def _mine(key: str, generation: int, owner: str) -> Any:
    # The owner (host:pid:uuid, fresh per claim) guards against ABA: if the row is deleted
    # (``registry rm``/gc) and claimed again, the generation restarts at 1, the owner does not.
    return sa.and_(_t.c.key == key, _t.c.generation == generation, _t.c.owner == owner, _t.c.status == TRAINING)


def publish_ready(engine: sa.Engine, key: str, generation: int, owner: str, values: dict[str, Any]) -> bool:
    """Turn this claim's build ready; False when the claim is stale (refused)."""
    with engine.begin() as conn:
        res = conn.execute(sa.update(_t).where(_mine(key, generation, owner)).values(status=READY, **values))
    return bool(res.rowcount == 1)


def mark_failed(engine: sa.Engine, key: str, generation: int, owner: str, message: str, *, count: bool) -> None:
    """Record this claim's build as failed (``count``: add one to the failure count)."""
    now = time.time()
    try:
        with engine.begin() as conn:
            conn.execute(
                sa.update(_t)
                .where(_mine(key, generation, owner))
                .values(
                    status=FAILED,
                    failures=_t.c.failures + (1 if count else 0),
                    last_error=message[:2000],
                    lease_expires=None,
                    updated_at=now,
                )
            )
    except Exception as exc:  # the lease expires anyway; keep the caller's real error
        _log.warning("CVAE %s: could not record the failed build (%s)", key[:12], root_cause(exc))


def drop_row(engine: sa.Engine, row: dict[str, Any]) -> bool:
    """Delete a row and its uses, only if it is unchanged since ``row`` was read."""
    key = str(row["key"])
    with engine.begin() as conn:
        res = conn.execute(
            sa.delete(_t).where(_t.c.key == key, _t.c.generation == row["generation"], _t.c.status == row["status"])
        )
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
            "created_at": time.time(),
        },
    )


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

    def renew(self) -> bool:
        """Extend the lease now; False once the generation has moved on (lease lost)."""
        now = time.time()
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
        if res.rowcount != 1:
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
            except Exception as exc:  # keep trying; the publish guard is the safety net
                if not warned:
                    _log.warning("CVAE %s: lease renewal failed (%s); retrying", self.key[:12], root_cause(exc))
                    warned = True

    def callback(self, step: int, _loss: float) -> None:
        self.progress = step
        if self.lost.is_set():
            raise LeaseLost(f"CVAE {self.key[:12]}: lease lost at step {step}")
