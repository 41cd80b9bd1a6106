"""What the registry hands back: results of ``get_or_train``, rows for ``list``/``show``, gc reports."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from autorl.latent._artifact import CVAEArtifact

__all__ = ["GCReport", "RegistryEntry", "RegistryResult", "RegistryUse", "entry_from_row"]


@dataclass(frozen=True, kw_only=True, eq=False)
class RegistryResult:
    """What :meth:`CVAERegistry.get_or_train` returns."""

    key: str
    """The artifact's content-addressed key."""
    artifact: CVAEArtifact
    """The frozen weights and their training record."""
    reused: bool
    """True when this call loaded an artifact someone trained; False when it trained it."""
    steps: int
    """Updates the CVAE was trained for."""
    seconds: float
    """Wall seconds its training took (what a reuse saves)."""
    stop_reason: str
    """``plateau``, ``max_steps`` or ``fixed``."""
    final_recon_loss: float
    """Mean reconstruction loss over the last window."""
    generation: int
    """Claim generation that published the artifact (1 unless a build was taken over)."""
    artifact_id: str
    """Optuna artifact id of the payload in the store."""
    call_seconds: float
    """Wall seconds this call took (waiting and loading, or training and publishing)."""
    superseded: bool = False
    """This call trained, lost its lease to a takeover, and loaded the winner's artifact."""

    @property
    def seconds_saved(self) -> float:
        """CVAE seconds this call did not spend (the recorded cost when reused, else 0)."""
        return self.seconds if self.reused else 0.0

    def to_dict(self) -> dict[str, Any]:
        """Everything but the weights (what ``autorl pretrain --json`` prints)."""
        return {
            "key": self.key,
            "reused": self.reused,
            "steps": self.steps,
            "seconds": self.seconds,
            "stop_reason": self.stop_reason,
            "final_recon_loss": self.final_recon_loss,
            "final_kl_loss": self.artifact.final_kl_loss,
            "generation": self.generation,
            "artifact_id": self.artifact_id,
            "call_seconds": self.call_seconds,
            "seconds_saved": self.seconds_saved,
            "superseded": self.superseded,
        }


@dataclass(frozen=True, kw_only=True)
class RegistryUse:
    """One consumer's use of a CVAE (a row of ``autorl_cvae_uses``)."""

    consumer: str
    reused: bool
    seconds_saved: float
    created_at: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "consumer": self.consumer,
            "reused": self.reused,
            "seconds_saved": self.seconds_saved,
            "created_at": self.created_at,
        }


@dataclass(frozen=True, kw_only=True)
class RegistryEntry:
    """One row of ``autorl_cvae_artifacts``, as ``list``/``show`` report it."""

    key: str
    status: str
    """``training``, ``ready`` or ``failed``."""
    generation: int
    owner: str | None
    lease_expires: float | None
    progress_steps: int
    step_limit: int | None
    failures: int
    last_error: str | None
    artifact_id: str | None
    checksum: str | None
    size_bytes: int | None
    store: str | None
    task: str | None
    source_key: str | None
    steps: int | None
    seconds: float | None
    stop_reason: str | None
    final_recon_loss: float | None
    created_at: float
    updated_at: float
    ready_at: float | None
    last_used_at: float | None = None
    """When a consumer last loaded it (database time); gc keeps recently used artifacts."""
    key_document: dict[str, Any] = field(default_factory=dict)
    """The JSON whose sha256 is the key (``show`` only)."""
    summary: dict[str, Any] = field(default_factory=dict)
    """Training metadata without the loss history (``show`` only)."""
    uses: tuple[RegistryUse, ...] = ()

    @property
    def reuses(self) -> int:
        return sum(1 for u in self.uses if u.reused)

    @property
    def seconds_saved(self) -> float:
        return sum(u.seconds_saved for u in self.uses)

    def to_dict(self, *, detail: bool = False) -> dict[str, Any]:
        skip = ("key_document", "summary", "uses")
        d: dict[str, Any] = {k: v for k, v in self.__dict__.items() if k not in skip}
        d["uses"] = len(self.uses)
        d["reuses"] = self.reuses
        d["seconds_saved"] = self.seconds_saved
        if detail:
            d["key_document"] = self.key_document
            d["summary"] = self.summary
            d["uses"] = [u.to_dict() for u in self.uses]
        return d


def _loads(text: Any) -> dict[str, Any]:
    if not text:
        return {}
    value = json.loads(text)
    return value if isinstance(value, dict) else {}


def entry_from_row(row: dict[str, Any], uses: tuple[RegistryUse, ...] = (), *, detail: bool = False) -> RegistryEntry:
    return RegistryEntry(
        key=str(row["key"]),
        status=str(row["status"]),
        generation=int(row["generation"]),
        owner=row["owner"],
        lease_expires=row["lease_expires"],
        progress_steps=int(row["progress_steps"] or 0),
        step_limit=row["step_limit"],
        failures=int(row["failures"] or 0),
        last_error=row["last_error"],
        artifact_id=row["artifact_id"],
        checksum=row["checksum"],
        size_bytes=row["size_bytes"],
        store=row["store"],
        task=row["task"],
        source_key=row["source_key"],
        steps=row["steps"],
        seconds=row["seconds"],
        stop_reason=row["stop_reason"],
        final_recon_loss=row["final_recon_loss"],
        created_at=float(row["created_at"]),
        updated_at=float(row["updated_at"]),
        ready_at=row["ready_at"],
        last_used_at=row.get("last_used_at"),
        key_document=_loads(row["key_json"]) if detail else {},
        summary=_loads(row["summary_json"]) if detail else {},
        uses=uses,
    )


@dataclass(frozen=True, kw_only=True)
class GCReport:
    """What :meth:`CVAERegistry.gc` removed (or would remove, with ``dry_run``)."""

    failed: tuple[str, ...] = ()
    """Keys of failed builds whose rows were dropped."""
    abandoned: tuple[str, ...] = ()
    """Keys of builds whose lease expired long ago (trainer gone) whose rows were dropped."""
    unreferenced: tuple[str, ...] = ()
    """Ready artifacts no trial or consumer references, dropped with their payload."""
    orphan_payloads: tuple[str, ...] = ()
    """Artifact ids in the registry study that no row points to (stale uploads), removed."""
    dry_run: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "failed": list(self.failed),
            "abandoned": list(self.abandoned),
            "unreferenced": list(self.unreferenced),
            "orphan_payloads": list(self.orphan_payloads),
            "dry_run": self.dry_run,
        }
