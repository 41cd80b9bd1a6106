"""Garbage collection of the CVAE registry: failed rows, abandoned builds, unreferenced artifacts
and stray payloads (``autorl registry gc``).

A mixin of :class:`~autorl.latent.CVAERegistry` (its own module: one job, build-once, there; clean
up, here). It uses the registry's database helpers and the one deletion path it shares with
``delete`` (``_drop`` / ``_discard_payload``).

**Deletion.** gc removes a payload only if its artifact id is an Optuna uuid *and* an artifact of
the registry study; it refuses a minimum age below the lease, and its ``DELETE`` re-checks, by the
database's clock, that the row has no live lease, was not used within that age, and (when ready)
has no recorded use.
"""

from __future__ import annotations

import builtins
import json
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from autorl._db import root_cause
from autorl._optuna_compat import study_id, study_storage
from autorl.errors import RegistryError
from autorl.latent._claims import FAILED, READY, TRAINING, read_rows, uses_by_key
from autorl.latent._results import GCReport

if TYPE_CHECKING:
    import sqlalchemy as sa

    from autorl._optuna_compat import ArtifactStore

__all__ = ["TRIAL_ATTR_CVAE_KEY", "RegistryGC"]

T = TypeVar("T")

TRIAL_ATTR_CVAE_KEY = "cvae_key"
"""Trial user attribute through which a trial references its CVAE (read by :meth:`RegistryGC.gc`)."""


def _check_min_age(min_age_seconds: object, lease_seconds: float) -> float:
    """gc's minimum age: a number of seconds ≥ the lease."""
    if isinstance(min_age_seconds, bool) or not isinstance(min_age_seconds, (int, float)):
        raise RegistryError(f"min_age_seconds: must be a number of seconds, got {min_age_seconds!r}")
    value = float(min_age_seconds)
    if not value >= lease_seconds:  # also refuses NaN
        raise RegistryError(
            f"min_age_seconds: must be at least the lease ({lease_seconds:g} s; AUTORL_CVAE_LEASE_SECONDS), "
            f"got {min_age_seconds!r}: a younger artifact may be in use or a live build merely slow to renew"
        )
    return value


class RegistryGC:
    """``gc`` and its scans; mixed into :class:`~autorl.latent.CVAERegistry`, whose members it uses."""

    if TYPE_CHECKING:  # provided by CVAERegistry
        _engine: sa.Engine
        _store: ArtifactStore | None
        study_name: str

        @property
        def lease_seconds(self) -> float: ...

        def _db(self, what: str, fn: Callable[[], T]) -> T: ...
        def _ensure_tables(self) -> None: ...
        def _drop(self, row: dict[str, Any], *, idle_seconds: float | None = None) -> bool: ...
        def _optuna_storage(self) -> Any: ...
        def _registry_study(self) -> Any: ...
        def _discard_payload(self, artifact_id: object, *, study: Any = None) -> bool: ...

    def gc(self, *, dry_run: bool = False, min_age_seconds: float = 3600.0) -> GCReport:
        """Remove failed rows, long-abandoned builds, unreferenced artifacts and stray payloads.

        A ready artifact is *referenced* when a row of ``autorl_cvae_uses`` names it, or a
        trial of any study in the storage has the user attribute ``cvae_key`` (see
        :data:`TRIAL_ATTR_CVAE_KEY`) equal to it. Kept, by the database's clock: artifacts
        published or loaded (``last_used_at``) less than ``min_age_seconds`` ago (their
        consumer may not have recorded its use yet), builds whose lease expired less than that
        long ago, and every row with a live lease. The ``DELETE`` re-checks all of it, so a use
        recorded after gc read the rows still wins.

        Raises:
            RegistryError: ``min_age_seconds`` is below the lease (a build that is alive but
                slow to renew, or an artifact being loaded, could be removed).
        """
        min_age = _check_min_age(min_age_seconds, self.lease_seconds)
        self._ensure_tables()
        rows = self._db("gc: reading the registry", lambda: read_rows(self._engine))
        referenced = set(self._db("gc: reading the uses", lambda: uses_by_key(self._engine))) | self._trial_references()
        groups: dict[str, list[dict[str, Any]]] = {"failed": [], "abandoned": [], "unreferenced": []}
        for row in rows:
            cutoff = float(row["db_now"]) - min_age
            idle = float(row["last_used_at"] or 0.0) < cutoff
            if row["status"] == FAILED:
                if idle:
                    groups["failed"].append(row)
            elif row["status"] == TRAINING and float(row["lease_expires"] or 0.0) < cutoff:
                groups["abandoned"].append(row)
            elif (
                row["status"] == READY
                and row["key"] not in referenced
                and float(row["ready_at"] if row["ready_at"] is not None else row["db_now"]) < cutoff
                and idle
            ):
                groups["unreferenced"].append(row)
        removed = {
            name: tuple(str(r["key"]) for r in group if dry_run or self._drop(r, idle_seconds=min_age))
            for name, group in groups.items()
        }
        orphans = self._orphan_payloads(remove=not dry_run)
        return GCReport(
            failed=removed["failed"],
            abandoned=removed["abandoned"],
            unreferenced=removed["unreferenced"],
            orphan_payloads=tuple(orphans),
            dry_run=dry_run,
        )

    def _trial_references(self) -> set[str]:
        """Keys named by the ``cvae_key`` user attribute of any trial in any study."""
        try:
            storage = self._optuna_storage()
            keys: set[str] = set()
            for study in storage.get_all_studies():
                if study.study_name == self.study_name:
                    continue
                for trial in storage.get_all_trials(study_id(study), deepcopy=False):
                    value = trial.user_attrs.get(TRIAL_ATTR_CVAE_KEY)
                    if isinstance(value, str):
                        keys.add(value)
            return keys
        except RegistryError:
            raise
        except Exception as exc:  # never delete anything on a failed scan
            raise RegistryError(f"gc: cannot scan trials for CVAE references ({root_cause(exc)})") from exc

    def _orphan_payloads(self, *, remove: bool) -> builtins.list[str]:
        """Registry-study artifacts that no row points to (uploads of refused builds)."""
        from autorl._optuna_compat import ARTIFACTS_ATTR_PREFIX

        if self._store is None:
            return []
        study = self._registry_study()
        # attributes first, rows second: an upload seen here belongs to a row read below
        attrs = study_storage(study).get_study_system_attrs(study_id(study))
        rows = {str(r["key"]): r for r in self._db("gc: reading the registry", lambda: read_rows(self._engine))}
        live = {str(r["artifact_id"]) for r in rows.values() if r["artifact_id"]}
        orphans = []
        for attr, raw in attrs.items():
            if not attr.startswith(ARTIFACTS_ATTR_PREFIX):
                continue
            meta = json.loads(raw) if isinstance(raw, str) else raw
            if not isinstance(meta, dict):
                continue  # a tombstone
            artifact_id = str(meta.get("artifact_id", ""))
            if artifact_id in live or attr != ARTIFACTS_ATTR_PREFIX + artifact_id:
                continue
            key = str(meta.get("filename", "")).removeprefix("cvae-").removesuffix(".pt")
            if rows.get(key, {}).get("status") == TRAINING:
                continue  # a build may be between its upload and its publish
            if remove and not self._discard_payload(artifact_id, study=study):
                continue
            orphans.append(artifact_id)
        return orphans
