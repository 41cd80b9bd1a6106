"""The CVAE artifact registry: train each latent space once, reuse it everywhere.

``CVAERegistry.get_or_train(config, dataset)`` returns the artifact for the config's key,
training it only when no ready artifact exists. Across threads, processes and machines
exactly one caller trains a key, following the claim design prototyped for DESIGN.md §3,
one row per key in ``autorl_cvae_artifacts`` and each step a single statement:

1. **claim** a new key: ``INSERT … ON CONFLICT DO NOTHING`` (status ``training``,
   generation 1, owner, lease expiry); the caller whose insert wrote the row trains;
2. **take over** a failed or lease-expired build: ``UPDATE … SET generation = generation + 1
   WHERE generation = :seen AND (status = 'failed' OR lease_expires < NOW)``, the row count
   saying who won; a killed trainer's build counts as failed, and after ``max_failed_builds``
   failed builds callers get a :class:`RegistryError` naming the last error;
3. **renew** the lease from a background thread while training (``UPDATE … WHERE
   generation = :mine AND owner = :me``); when the renewal finds the claim gone, training
   stops (the owner token, fresh per claim, also protects against a deleted row being
   claimed again with generation 1);
4. **publish**: payload to a temp file, then to the artifact store (``upload_artifact`` on
   the registry study), then ``UPDATE … SET status = 'ready' WHERE generation = :mine``. A
   stale builder (paused past its lease while someone else took over) is refused here; its
   upload is removed and it loads the winner's artifact instead;
5. **wait**: everyone else polls the row (with a timeout) until it is ready, then records
   its use (``last_used_at``, and a row keyed by (key, consumer) so a retried trial never
   double-counts the compute it saved) *before* it loads and verifies the payload's sha256,
   so that a gc deciding at the same moment either sees the use or has already removed the
   row (then the caller re-reads); a reader never sees a half-written artifact because the
   row turns ready only after the bytes are complete.

The bytes go through an Optuna artifact store, attached to a dedicated study
(:data:`REGISTRY_STUDY`) in an Optuna ``RDBStorage`` on the same URL, so they appear in
optuna-dashboard and survive the deletion of user studies.

**Clocks.** Leases and ages use the database's clock, computed inside each statement
(:func:`autorl._db.db_now`): a worker whose clock is minutes off, or in another time zone,
neither takes over a live lease nor keeps a dead one alive. Only the wait timeout and
progress bars use the local (monotonic) clock.

**Blips.** Every statement of the protocol is idempotent or re-checked, and is retried on
transient errors (:func:`autorl._db.retry_transient`: connection dropped, server restarted,
SQLite locked) for up to 30 s (``AUTORL_DB_RETRY_SECONDS``): the wait loop's reads, claims
and takeovers (a claim that committed although its call failed is recognised by its owner
token on the next read), lease renewals (:class:`._claims.Lease`), the publish ``UPDATE`` (a
refusal is double-checked against the row before the upload is removed), and use records.

**Deletion.** ``delete`` removes a payload only if its artifact id is an Optuna uuid *and* an
artifact of the registry study (:meth:`CVAERegistry._discard_payload`); ``gc`` (its own module,
:mod:`autorl.latent._gc`) removes through the same path.

**Size.** Over the 600-line guide (about 750 lines, half of them docstrings) on purpose: what is
left is one concept, the build-once protocol (claim, wait, take over, build, publish, load), whose
paths share its invariants (generation, owner token, "bytes first, then the row"). Its other jobs
live beside it: garbage collection in :mod:`._gc`, each SQL step in :mod:`._claims`, the settings
and the environment in :mod:`._settings`, the byte format in :mod:`._payload`.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import socket
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import sqlalchemy as sa

from autorl._db import create_engine, release_engine, retry_seconds, retry_transient, retrying, root_cause
from autorl._fs import canonical_json
from autorl._optuna_compat import open_optuna_storage, rdb_engine, study_id, study_storage
from autorl.data import OfflineDataset
from autorl.errors import ArtifactError, RegistryError
from autorl.latent._artifact import CVAEArtifact
from autorl.latent._claims import (
    FAILED,
    READY,
    TRAINING,
    Lease,
    LeaseLost,
    claim,
    drop_row,
    forget_use,
    mark_failed,
    publish_ready,
    read_row,
    read_rows,
    record_use,
    take_over,
    touch_ready,
    uses_by_key,
)
from autorl.latent._config import CVAEConfig
from autorl.latent._db import ensure_tables
from autorl.latent._gc import TRIAL_ATTR_CVAE_KEY, RegistryGC
from autorl.latent._key import cvae_key, key_document, validate_key
from autorl.latent._results import GCReport, RegistryEntry, RegistryResult, RegistryUse, entry_from_row
from autorl.latent._settings import RegistrySettings
from autorl.latent._store import describe_store, resolve_artifact_store, validate_artifact_id

if TYPE_CHECKING:
    from autorl._optuna_compat import ArtifactStore

__all__ = [
    "REGISTRY_STUDY",
    "TRIAL_ATTR_CVAE_KEY",
    "CVAERegistry",
    "GCReport",
    "RegistryEntry",
    "RegistryResult",
    "RegistryUse",
    "open_registry",
]

_log = logging.getLogger("autorl.latent.registry")
T = TypeVar("T")

REGISTRY_STUDY = "autorl-cvae-registry"
"""Optuna study that holds every CVAE payload (never a user study, so deleting one is safe)."""


# -- the registry --------------------------------------------------------------------------
class CVAERegistry(RegistryGC):
    """Content-addressed store of trained CVAEs with exactly-once training (``gc``: :class:`~autorl.latent._gc.RegistryGC`).

    Args:
        storage: SQLAlchemy URL of the database (the same one as the Optuna storage), e.g.
            ``sqlite:///studies/reach.db`` or ``postgresql+psycopg2://user@host/db``.
        artifacts: Where payload bytes go: a directory (``FileSystemArtifactStore``), an
            ``s3://bucket`` URL, or any Optuna ``ArtifactStore``. May be None for read-only
            row queries (``list``/``show``).
        lease_seconds, poll_seconds, wait_timeout, max_failed_builds, renew_seconds: the
            :class:`~autorl.latent._settings.RegistrySettings` (None: ``AUTORL_CVAE_*`` from the
            environment, else the defaults: a 60 s lease, 1 s polls, 24 h waits, 3 failed builds).
        study_name: Optuna study that holds the payloads.

    Example:
        >>> import tempfile, pathlib
        >>> from autorl.data import make_synthetic_dataset
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> reg = CVAERegistry(f"sqlite:///{root}/db.sqlite", root / "artifacts")
        >>> cfg = CVAEConfig(fixed_steps=3, hidden_units=(8,))
        >>> ds = make_synthetic_dataset(n_episodes=2)
        >>> first = reg.get_or_train(cfg, ds, progress=False)
        >>> again = reg.get_or_train(cfg, ds, progress=False)
        >>> first.reused, again.reused, first.key == again.key
        (False, True, True)
        >>> reg.close()
    """

    def __init__(
        self,
        storage: str,
        artifacts: str | os.PathLike[str] | ArtifactStore | None,
        *,
        lease_seconds: float | None = None,
        poll_seconds: float | None = None,
        wait_timeout: float | None = None,
        max_failed_builds: int | None = None,
        renew_seconds: float | None = None,
        study_name: str = REGISTRY_STUDY,
        num_threads: int | None = 1,
    ) -> None:
        if not isinstance(storage, str) or not storage:
            raise RegistryError("storage: expected a SQLAlchemy URL string such as sqlite:///studies/x.db")
        self.storage_url = storage
        self._engine = create_engine(storage)
        self._store: ArtifactStore | None = None if artifacts is None else resolve_artifact_store(artifacts)
        self.settings = RegistrySettings.from_environment(
            lease_seconds=lease_seconds,
            poll_seconds=poll_seconds,
            wait_timeout=wait_timeout,
            max_failed_builds=max_failed_builds,
            renew_seconds=renew_seconds,
        )
        self.study_name = study_name
        self.num_threads = num_threads
        """Torch threads of the CVAEs this registry trains (:func:`~autorl.latent.fit_cvae`; None: leave as is)."""
        self._tables_ready = False
        self._optuna: Any = None
        self._lock = threading.Lock()

    # -- settings (read-only views of :attr:`settings`) ----------------------------------------
    @property
    def lease_seconds(self) -> float:
        return float(self.settings.lease_seconds)

    @property
    def poll_seconds(self) -> float:
        return float(self.settings.poll_seconds)

    @property
    def wait_timeout(self) -> float:
        return float(self.settings.wait_timeout)

    @property
    def renew_seconds(self) -> float:
        return self.settings.renew_every

    @property
    def max_failed_builds(self) -> int:
        return self.settings.max_failed_builds

    # -- plumbing ---------------------------------------------------------------------------
    def __enter__(self) -> CVAERegistry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release database connections."""
        release_engine(self._engine)
        if self._optuna is not None:
            with contextlib.suppress(Exception):
                release_engine(rdb_engine(self._optuna))

    @property
    def store(self) -> ArtifactStore:
        if self._store is None:
            raise RegistryError("this registry was opened without an artifact store; pass artifacts= (--artifacts)")
        return self._store

    def _db(self, what: str, fn: Callable[[], T]) -> T:
        """``fn()`` (one idempotent statement), retrying database blips; a RegistryError when the
        database stays unreachable."""
        try:
            return retry_transient(what, fn)
        except RegistryError:
            raise
        except sa.exc.SQLAlchemyError as exc:
            raise RegistryError(f"{what} failed ({type(root_cause(exc)).__name__}: {root_cause(exc)})") from exc

    def _ensure_tables(self) -> None:
        if not self._tables_ready:
            with self._lock:
                if not self._tables_ready:
                    ensure_tables(self._engine)
                    self._tables_ready = True

    def _optuna_storage(self) -> Any:
        with self._lock:
            if self._optuna is None:
                self._optuna = open_optuna_storage(self.storage_url)
            return self._optuna

    def _registry_study(self) -> Any:
        """The registry study (created once, race-safe), as an ``optuna.Study``."""
        import optuna
        from optuna.exceptions import DuplicatedStudyError

        storage = self._optuna_storage()

        def get_or_create() -> Any:
            try:
                storage.get_study_id_from_name(self.study_name)
            except KeyError:
                try:
                    sid = storage.create_new_study(
                        directions=[optuna.study.StudyDirection.MINIMIZE], study_name=self.study_name
                    )
                    storage.set_study_user_attr(
                        sid,
                        "description",
                        "autorl CVAE registry: one artifact per CVAE key (see autorl_cvae_artifacts)",
                    )
                except DuplicatedStudyError:
                    pass
            return optuna.load_study(study_name=self.study_name, storage=storage)

        return retrying(f"opening the registry study {self.study_name!r}", get_or_create)

    # -- public API -------------------------------------------------------------------------
    def key_for(self, config: CVAEConfig, dataset: OfflineDataset, *, source_key: str | None = None) -> str:
        """Same as :func:`cvae_key`."""
        return cvae_key(config, dataset, source_key=source_key)

    def get_or_train(
        self,
        config: CVAEConfig,
        dataset: OfflineDataset,
        *,
        consumer: str | None = None,
        source_key: str | None = None,
        progress: bool = True,
        wait_timeout: float | None = None,
    ) -> RegistryResult:
        """The CVAE for ``config`` on ``dataset``: loaded if ready, else trained exactly once.

        Args:
            config: Pre-training settings.
            dataset: The data to train on (D′ of Algorithm 2, usually the distilled subset).
            consumer: Who uses it (e.g. ``"<study>#<trial number>"``); recorded once per
                (key, consumer) so the compute saved is never double-counted.
            source_key: Identify the data by this key (the distilled-subset key) instead
                of the dataset fingerprint.
            progress: Progress bars on stderr (training, or waiting for another worker).
            wait_timeout: Override the registry's wait timeout for this call.

        Raises:
            RegistryError: waiting timed out, the key failed ``max_failed_builds`` times,
                or the database/store is unreachable.
            ArtifactError: the ready payload is missing or fails its checksum.
            TrainingError: this call's training failed (recorded; the next call retries).
        """
        started = time.monotonic()
        key = cvae_key(config, dataset, source_key=source_key)
        if consumer is not None and (not isinstance(consumer, str) or not consumer or len(consumer) > 300):
            raise RegistryError(f"consumer: expected a non-empty string of at most 300 characters, got {consumer!r}")
        self._ensure_tables()
        deadline = started + (wait_timeout if wait_timeout is not None else self.wait_timeout)
        superseded = False
        bar: Any = None
        mine = ""  # owner token of this call's last claim or takeover attempt
        try:
            while True:
                row = self._db(f"CVAE {key[:12]}: reading its row", lambda: read_row(self._engine, key))
                generation: int | None = None
                owner = ""
                if row is not None and mine and row["owner"] == mine and row["status"] == TRAINING:
                    # our claim/takeover committed although its call reported an error (a blip)
                    generation, owner = int(row["generation"]), mine
                    _log.info("CVAE %s: the claim of generation %d was ours", key[:12], generation)
                elif row is None:
                    owner = mine = self._owner()
                    values = self._new_row(key, config, dataset, source_key, owner)
                    if self._db(
                        f"CVAE {key[:12]}: claiming it",
                        functools.partial(claim, self._engine, values, lease_seconds=self.lease_seconds),
                    ):
                        _log.info("CVAE %s: claimed (generation 1) by %s", key[:12], owner)
                        generation = 1
                elif row["status"] == READY:
                    loaded = self._use_and_load(row, consumer)
                    if loaded is None:
                        continue  # removed or replaced since it was read: read again
                    return self._result(row, loaded, reused=True, started=started, superseded=superseded)
                elif row["status"] == FAILED or float(row["lease_expires"] or 0.0) < float(row["db_now"]):
                    expired = row["status"] == TRAINING
                    failures = int(row["failures"]) + (1 if expired else 0)
                    if failures >= self.max_failed_builds:
                        self._give_up(row, failures)
                    owner = mine = self._owner()
                    values = self._lease_values(owner, config) | {"failures": failures}
                    if self._db(
                        f"CVAE {key[:12]}: taking its build over",
                        functools.partial(
                            take_over, self._engine, row, values=values, lease_seconds=self.lease_seconds
                        ),
                    ):
                        generation = int(row["generation"]) + 1
                        why = f"lease of {row['owner']} expired" if expired else "the last build failed"
                        _log.warning("CVAE %s: took over the build (%s; generation %d)", key[:12], why, generation)
                else:  # another worker holds a live lease (by the database's clock): wait for it
                    if time.monotonic() > deadline:
                        raise RegistryError(
                            f"CVAE {key[:12]}: timed out waiting for {row['owner']} to finish training "
                            f"(step {row['progress_steps']}); raise the wait timeout or check that worker"
                        )
                    bar = self._waiting_bar(bar, row, key, config, progress)
                    time.sleep(self.poll_seconds)
                    continue
                if generation is None:
                    continue  # lost a race: re-read the row
                result = self._build(key, generation, owner, config, dataset, source_key, consumer, progress, started)
                if result is not None:
                    return result
                superseded = True  # lost the lease mid-build: wait for the winner and load
                mine = ""
        finally:
            if bar is not None:
                bar.close()

    def _use_and_load(self, row: dict[str, Any], consumer: str | None) -> CVAEArtifact | None:
        """Record the use of a ready row, *then* load its payload; None when the row changed.

        The order matters: ``last_used_at`` (and the consumer's use row) are committed before the
        payload is read, so a concurrent gc's conditional ``DELETE`` refuses the row; if gc won
        the race instead, :func:`touch_ready` finds no row and nothing is loaded.
        """
        key = str(row["key"])
        validate_artifact_id(row["artifact_id"])  # a tampered row fails here, before anything is recorded
        if not self._db(f"CVAE {key[:12]}: recording its use", lambda: touch_ready(self._engine, row)):
            return None
        new_use = self._record_use(key, consumer, reused=True, seconds_saved=float(row["seconds"] or 0.0))
        try:
            return self._load_row(row)
        except BaseException:
            if new_use and consumer is not None:  # a use that never happened; keep the old one of a retry
                with contextlib.suppress(Exception):
                    forget_use(self._engine, key, consumer)
            raise

    def load(self, key: str) -> CVAEArtifact:
        """Load and verify the ready artifact ``key``.

        Raises:
            RegistryError: invalid key, no such key, or not ready yet.
            ArtifactError: payload missing, corrupt (checksum mismatch) or unreadable.
        """
        validate_key(key)
        self._ensure_tables()
        row = read_row(self._engine, key)
        if row is None:
            raise RegistryError(f"no CVAE with key {key}; see `autorl registry list`")
        if row["status"] != READY:
            raise RegistryError(f"CVAE {key[:12]} is not ready (status {row['status']}); nothing is loaded before then")
        artifact = self._use_and_load(row, None)
        if artifact is None:
            raise RegistryError(f"CVAE {key[:12]} changed while loading (removed or rebuilt); try again")
        return artifact

    def list(self, *, status: str | None = None) -> list[RegistryEntry]:
        """Every registry row (newest first), optionally only those with one status."""
        if status is not None and status not in (TRAINING, READY, FAILED):
            raise RegistryError(f"status: expected training, ready or failed, got {status!r}")
        self._ensure_tables()
        rows = read_rows(self._engine, status=status)
        uses = uses_by_key(self._engine)
        return [entry_from_row(r, uses.get(r["key"], ())) for r in rows]

    def show(self, key: str) -> RegistryEntry:
        """One row in full: key document, training summary (no weights), uses."""
        validate_key(key)
        self._ensure_tables()
        row = read_row(self._engine, key)
        if row is None:
            raise RegistryError(f"no CVAE with key {key}; see `autorl registry list`")
        return entry_from_row(row, uses_by_key(self._engine, key).get(key, ()), detail=True)

    def uses(self, key: str) -> tuple[RegistryUse, ...]:
        """Who used ``key`` (one row per consumer)."""
        return self.show(key).uses

    def record_use(self, key: str, consumer: str, *, reused: bool, seconds_saved: float = 0.0) -> bool:
        """Record that ``consumer`` used ``key``; False when that pair was already recorded."""
        validate_key(key)
        self._ensure_tables()
        return self._record_use(key, consumer, reused=reused, seconds_saved=seconds_saved)

    def delete(self, key: str) -> bool:
        """Drop ``key``'s row, uses and payload (any status); True if a row was dropped.

        The payload is removed only when the row's artifact id is a valid Optuna artifact id of
        the registry study (:meth:`_discard_payload`); anything else (a tampered row, another
        study's artifact) is left in place with a warning. The next ``get_or_train`` for the
        key trains it again.
        """
        validate_key(key)
        self._ensure_tables()
        row = self._db(f"CVAE {key[:12]}: reading its row", lambda: read_row(self._engine, key))
        return row is not None and self._drop(row)

    # -- claim / build / publish -------------------------------------------------------------
    @staticmethod
    def _owner() -> str:
        return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"

    @staticmethod
    def _lease_values(owner: str, config: CVAEConfig) -> dict[str, Any]:
        # the lease's times are the database's, set by the claim/takeover statement itself
        return {"owner": owner, "progress_steps": 0, "step_limit": config.step_limit}

    def _new_row(
        self,
        key: str,
        config: CVAEConfig,
        dataset: OfflineDataset,
        source_key: str | None,
        owner: str,
    ) -> dict[str, Any]:
        doc = key_document(config, dataset, source_key=source_key)
        return {
            "key": key,
            "status": TRAINING,
            "generation": 1,
            "failures": 0,
            "store": describe_store(self._store) if self._store is not None else None,
            "task": doc["task"],
            "source_key": doc["source"],
            "key_json": canonical_json(doc),
            **self._lease_values(owner, config),
        }

    def _give_up(self, row: dict[str, Any], failures: int) -> None:
        key = str(row["key"])
        last = row["last_error"] or f"trainer {row['owner']} stopped renewing its lease (killed?)"
        if row["status"] == TRAINING:  # a killed build: record it as the failure it was
            mark_failed(self._engine, key, int(row["generation"]), str(row["owner"]), last, count=True)
        raise RegistryError(
            f"CVAE {key[:12]}: {failures} failed builds (limit {self.max_failed_builds}); last error: {last}. "
            f"Fix the cause, then `autorl registry rm {key}` (or `autorl registry gc`) to try again"
        )

    def _build(
        self,
        key: str,
        generation: int,
        owner: str,
        config: CVAEConfig,
        dataset: OfflineDataset,
        source_key: str | None,
        consumer: str | None,
        progress: bool,
        started: float,
    ) -> RegistryResult | None:
        """Train and publish as ``generation``; None when the lease was lost (superseded)."""
        from autorl.latent._train import fit_cvae

        lease = Lease(self._engine, key, generation, owner, seconds=self.lease_seconds, every=self.renew_seconds)
        lease.start()
        try:
            try:
                store = self.store  # fail (and free the key) when there is nowhere to publish
                artifact = fit_cvae(
                    dataset,
                    config,
                    progress=progress,
                    source_key=source_key,
                    callback=lease.callback,
                    num_threads=self.num_threads,
                )
            except LeaseLost:
                _log.warning("CVAE %s: generation %d was taken over; not publishing", key[:12], generation)
                return None
            except Exception as exc:
                mark_failed(self._engine, key, generation, owner, f"{type(exc).__name__}: {exc}", count=True)
                raise
            except BaseException as exc:  # Ctrl-C / SystemExit: free the key now, not counted
                mark_failed(self._engine, key, generation, owner, f"interrupted ({type(exc).__name__})", count=False)
                raise
            try:
                row = self._publish(key, generation, artifact, lease, store)
            except Exception as exc:
                mark_failed(self._engine, key, generation, owner, f"publishing failed: {root_cause(exc)}", count=True)
                if isinstance(exc, RegistryError):
                    raise
                raise RegistryError(f"CVAE {key[:12]}: publishing failed ({root_cause(exc)})") from exc
        finally:
            lease.stop()
        if row is None:
            return None
        self._record_use(key, consumer, reused=False, seconds_saved=0.0)
        return self._result(row, artifact, reused=False, started=started, superseded=False)

    def _publish(
        self, key: str, generation: int, artifact: CVAEArtifact, lease: Lease, store: ArtifactStore
    ) -> dict[str, Any] | None:
        """temp file → artifact store → ``UPDATE … ready WHERE generation = :mine`` (Algorithm 2, line 14)."""
        from optuna.artifacts import upload_artifact

        from autorl.latent._payload import encode_artifact, sha256_bytes

        data = encode_artifact(artifact)
        checksum = sha256_bytes(data)
        # early refusal: do not upload what cannot be published (a blip is retried for the full
        # budget, not just the lease: a trained CVAE is worth waiting for)
        if not lease.renew(retry_seconds=retry_seconds()):
            _log.warning("CVAE %s: publish refused: generation %d was taken over", key[:12], generation)
            return None
        study = self._registry_study()
        with tempfile.TemporaryDirectory(prefix="autorl-cvae-") as tmp:
            path = Path(tmp) / f"cvae-{key}.pt"
            path.write_bytes(data)
            artifact_id = str(
                upload_artifact(
                    artifact_store=store, file_path=str(path), study_or_trial=study, mimetype="application/x-pytorch"
                )
            )
        meta = artifact.metadata
        summary = {k: v for k, v in meta.items() if k not in ("loss_history", "plateau_checks")}
        summary["plateau_checks"] = len(meta.get("plateau_checks", []))
        values = {
            "artifact_id": artifact_id,
            "checksum": checksum,
            "size_bytes": len(data),
            "store": describe_store(store),
            "summary_json": canonical_json(summary),
            "steps": artifact.steps,
            "seconds": artifact.seconds,
            "stop_reason": artifact.stop_reason,
            "final_recon_loss": artifact.final_recon_loss,
            "progress_steps": artifact.steps,
            "lease_expires": None,
            "last_error": None,
        }
        published = self._db(
            f"CVAE {key[:12]}: publishing it",
            lambda: publish_ready(self._engine, key, generation, lease.owner, values),
        )
        if not published:  # refused, or committed by an attempt whose reply was lost (a blip)?
            row = self._db(f"CVAE {key[:12]}: reading its row", lambda: read_row(self._engine, key))
            published = row is not None and row["status"] == READY and row["artifact_id"] == artifact_id
        if not published:
            _log.warning(
                "CVAE %s: publish refused: generation %d is stale (another worker took the build over); "
                "removing its upload %s",
                key[:12],
                generation,
                artifact_id,
            )
            self._discard_payload(artifact_id, study=study)
            return None
        with contextlib.suppress(Exception):  # a dashboard nicety only
            study.set_user_attr(
                f"cvae:{key}",
                {
                    "artifact_id": artifact_id,
                    "task": meta.get("dataset", {}).get("task"),
                    "steps": artifact.steps,
                    "seconds": round(artifact.seconds, 3),
                    "stop_reason": artifact.stop_reason,
                    "final_recon_loss": artifact.final_recon_loss,
                },
            )
        _log.info("CVAE %s: published %s (generation %d)", key[:12], artifact_id, generation)
        return self._db(f"CVAE {key[:12]}: reading its row", lambda: read_row(self._engine, key))

    def _registry_artifact(self, artifact_id: object, study: Any) -> str | None:
        """``artifact_id`` when it is a valid Optuna artifact id of the registry study, else None
        (logged): what may be removed from the store."""
        from autorl._optuna_compat import ARTIFACTS_ATTR_PREFIX

        try:
            valid = validate_artifact_id(artifact_id)
        except ArtifactError as exc:
            _log.warning("not removing a payload: %s", exc)
            return None
        attrs = study_storage(study).get_study_system_attrs(study_id(study))
        raw = attrs.get(ARTIFACTS_ATTR_PREFIX + valid)
        meta = json.loads(raw) if isinstance(raw, str) else raw
        if not isinstance(meta, dict) or meta.get("artifact_id") != valid:
            _log.warning(
                "not removing artifact %s: it is not an artifact of the registry study %r (another study's, "
                "or already removed)",
                valid,
                self.study_name,
            )
            return None
        return valid

    def _discard_payload(self, artifact_id: object, *, study: Any = None) -> bool:
        """Remove a registry payload from the store and its ``artifacts:<id>`` study attribute (so
        ``optuna.artifacts.get_all_artifact_meta`` lists what exists); True when removed. Refuses (False, logged) any id that is not a
        valid artifact id of the registry study, so a tampered row cannot point a removal at
        another file or another study's artifact."""
        from optuna.artifacts.exceptions import ArtifactNotFound

        from autorl._optuna_compat import ARTIFACTS_ATTR_PREFIX, remove_system_attr

        try:
            study = study if study is not None else self._registry_study()
            valid = self._registry_artifact(artifact_id, study)
            if valid is None:
                return False
            with contextlib.suppress(ArtifactNotFound):
                self.store.remove(valid)
            remove_system_attr(study, ARTIFACTS_ATTR_PREFIX + valid)  # not a null: Optuna's listing fails on one
        except Exception as exc:  # the row is gone; a stray payload is what gc's orphan scan is for
            _log.warning("could not remove payload %s (%s)", artifact_id, root_cause(exc))
            return False
        return True

    # -- load ---------------------------------------------------------------------------------
    def _load_row(self, row: dict[str, Any]) -> CVAEArtifact:
        from optuna.artifacts.exceptions import ArtifactNotFound

        from autorl.latent._payload import decode_artifact, sha256_bytes

        key = str(row["key"])
        artifact_id = validate_artifact_id(row["artifact_id"])
        source = f"CVAE {key[:12]} (artifact {artifact_id})"
        drop_hint = f"`autorl registry rm {key}` drops it so the next call retrains"
        try:
            with self.store.open_reader(artifact_id) as reader:
                data = reader.read()
        except ArtifactNotFound:
            raise ArtifactError(
                f"{source}: payload is missing from the artifact store {describe_store(self.store)}; {drop_hint}"
            ) from None
        except (OSError, ValueError) as exc:
            raise ArtifactError(f"{source}: cannot read the payload ({exc})") from None
        digest = sha256_bytes(data)
        if digest != row["checksum"]:
            raise ArtifactError(
                f"{source}: checksum mismatch (payload sha256 {digest[:12]}…, recorded "
                f"{str(row['checksum'])[:12]}…); the payload is corrupt and was not loaded; {drop_hint}"
            )
        return decode_artifact(data, expected_key=key, source=source)

    @staticmethod
    def _result(
        row: dict[str, Any], artifact: CVAEArtifact, *, reused: bool, started: float, superseded: bool
    ) -> RegistryResult:
        return RegistryResult(
            key=str(row["key"]),
            artifact=artifact,
            reused=reused,
            steps=artifact.steps,
            seconds=artifact.seconds,
            stop_reason=artifact.stop_reason,
            final_recon_loss=artifact.final_recon_loss,
            generation=int(row["generation"]),
            artifact_id=str(row["artifact_id"]),
            call_seconds=time.monotonic() - started,
            superseded=superseded,
        )

    def _waiting_bar(self, bar: Any, row: dict[str, Any], key: str, config: CVAEConfig, progress: bool) -> Any:
        if not progress:
            return None
        if bar is None:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=row["step_limit"] or config.step_limit,
                desc=f"waiting for cvae {key[:8]}",
                unit="step",
                file=sys.stderr,
                dynamic_ncols=True,
            )
        bar.update(max(0, int(row["progress_steps"] or 0) - bar.n))
        return bar

    # -- uses and gc helpers -------------------------------------------------------------------
    def _record_use(self, key: str, consumer: str | None, *, reused: bool, seconds_saved: float) -> bool:
        if consumer is None:
            return False
        return self._db(
            f"CVAE {key[:12]}: recording the use by {consumer}",
            lambda: record_use(self._engine, key, consumer, reused=reused, seconds_saved=seconds_saved),
        )

    def _drop(self, row: dict[str, Any], *, idle_seconds: float | None = None) -> bool:
        """Drop the row (if unchanged; with ``idle_seconds``, only under gc's conditions), then its payload."""
        key = str(row["key"])
        if not self._db(
            f"CVAE {key[:12]}: removing it", lambda: drop_row(self._engine, row, idle_seconds=idle_seconds)
        ):
            return False
        if row["artifact_id"] and self._store is not None:
            self._discard_payload(row["artifact_id"])
        return True


@contextlib.contextmanager
def open_registry(
    storage: str, artifacts: str | os.PathLike[str] | ArtifactStore | None, **kwargs: Any
) -> Iterator[CVAERegistry]:
    """``with open_registry(url, directory) as reg: …`` closes the connections afterwards."""
    reg = CVAERegistry(storage, artifacts, **kwargs)
    try:
        yield reg
    finally:
        reg.close()
