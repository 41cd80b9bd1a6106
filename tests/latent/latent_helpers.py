"""Helpers shared by the latent tests (imported as ``tests.latent.latent_helpers``)."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from autorl.latent import CVAEArtifact, CVAERegistry

TINY = {"hidden_units": (16, 16), "batch_size": 32}


def same_weights(a: CVAEArtifact, b: CVAEArtifact) -> bool:
    return all(torch.equal(a.encoder_state[k], b.encoder_state[k]) for k in a.encoder_state) and all(
        torch.equal(a.decoder_state[k], b.decoder_state[k]) for k in a.decoder_state
    )


@dataclass
class StoreHandle:
    """An ArtifactStore plus the test-only operations the contract suite needs."""

    kind: str
    store: Any
    root: Path | None = None

    def ids(self) -> list[str]:
        if self.kind == "memory":
            return list(self.store.ids())
        assert self.root is not None
        return sorted(p.name for p in self.root.iterdir())

    def read(self, artifact_id: str) -> bytes:
        with self.store.open_reader(artifact_id) as f:
            data: bytes = f.read()
        return data

    def overwrite(self, artifact_id: str, data: bytes) -> None:
        self.store.write(artifact_id, io.BytesIO(data))

    def remove(self, artifact_id: str) -> None:
        self.store.remove(artifact_id)


@dataclass
class RegistryFactory:
    url: str
    handle: StoreHandle
    opened: list[CVAERegistry] = field(default_factory=list)

    def __call__(self, store: Any = None, **kwargs: Any) -> CVAERegistry:
        kwargs.setdefault("poll_seconds", 0.05)
        kwargs.setdefault("lease_seconds", 5.0)
        reg = CVAERegistry(self.url, self.handle.store if store is None else store, **kwargs)
        self.opened.append(reg)
        return reg
