"""Fixtures of the latent tests: tiny data and configs, every (database, byte store) backend."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from autorl.data import OfflineDataset, make_synthetic_dataset
from autorl.latent import CVAEConfig, InMemoryArtifactStore
from tests.latent.latent_helpers import RegistryFactory, StoreHandle


@pytest.fixture(scope="session", autouse=True)
def _cache_optuna_alembic_scripts() -> Iterator[None]:
    """Speed only: each new ``RDBStorage`` re-reads Optuna's ~30 alembic revision files
    (≈0.6 s); the contract tests open dozens of fresh databases, so read them once."""
    from autorl._optuna_compat import cache_alembic_scripts

    with cache_alembic_scripts():
        yield


@pytest.fixture(scope="module")
def ds() -> OfflineDataset:
    """The training tests' dataset (test_train, test_payload, test_d3rlpy); test_key.py has its own."""
    return make_synthetic_dataset(n_episodes=12, seed=3)


@pytest.fixture
def tiny_ds() -> OfflineDataset:
    return make_synthetic_dataset(n_episodes=4, seed=5)


@pytest.fixture
def tiny_cfg() -> CVAEConfig:
    return CVAEConfig(fixed_steps=8, hidden_units=(8,), batch_size=16, seed=1)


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


@pytest.fixture
def make_registry(backend_url: str, store: StoreHandle) -> Iterator[RegistryFactory]:
    factory = RegistryFactory(backend_url, store)
    yield factory
    for reg in factory.opened:
        reg.close()
