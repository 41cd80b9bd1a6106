"""Fixtures of the latent tests: tiny data and configs, every (database, byte store) backend."""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from autorl.data import OfflineDataset, make_synthetic_dataset
from autorl.latent import CVAEConfig, CVAERegistry, InMemoryArtifactStore


@pytest.fixture(scope="session", autouse=True)
def _cache_optuna_alembic_scripts() -> Iterator[None]:
    """Speed only: each new ``RDBStorage`` re-reads Optuna's ~30 alembic revision files
    (≈0.6 s); the contract tests open dozens of fresh databases, so read them once."""
    from autorl._optuna_compat import cache_alembic_scripts

    with cache_alembic_scripts():
        yield


@pytest.fixture
def tiny_ds() -> OfflineDataset:
    return make_synthetic_dataset(n_episodes=4, seed=5)


@pytest.fixture
def tiny_cfg() -> CVAEConfig:
    return CVAEConfig(fixed_steps=8, hidden_units=(8,), batch_size=16, seed=1)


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


BACKENDS = [
    pytest.param(("sqlite", "filesystem"), id="sqlite-filesystem"),
    pytest.param(("sqlite", "memory"), id="sqlite-memory"),
    pytest.param(("postgresql", "filesystem"), id="postgresql-filesystem", marks=pytest.mark.postgres),
]
"""(database, byte store) pairs the contract suite runs over; the store is independent of the
database, so PostgreSQL runs with one store to keep the suite fast."""


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> tuple[str, str]:
    value: tuple[str, str] = request.param
    return value


@pytest.fixture
def store(backend: tuple[str, str], tmp_path: Path) -> StoreHandle:
    if backend[1] == "memory":
        return StoreHandle("memory", InMemoryArtifactStore())
    from optuna.artifacts import FileSystemArtifactStore

    root = tmp_path / "artifacts"
    root.mkdir()
    return StoreHandle("filesystem", FileSystemArtifactStore(root), root)


def _url(kind: str, request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if kind == "sqlite":
        return f"sqlite:///{tmp_path}/registry.db"
    url: str = request.getfixturevalue("postgres_url")
    return url


@pytest.fixture
def backend_url(backend: tuple[str, str], request: pytest.FixtureRequest, tmp_path: Path) -> str:
    return _url(backend[0], request, tmp_path)


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A fresh database of each kind (for tests that do not need a byte store)."""
    return _url(str(request.param), request, tmp_path)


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


@pytest.fixture
def make_registry(backend_url: str, store: StoreHandle) -> Iterator[RegistryFactory]:
    factory = RegistryFactory(backend_url, store)
    yield factory
    for reg in factory.opened:
        reg.close()
