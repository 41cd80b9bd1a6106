"""Shared fixtures: every test gets its own temp roots; tiny synthetic datasets."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from autorl.data import OfflineDataset, make_synthetic_dataset

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _isolated_roots(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Point every default storage root at a temp dir (Minari's conftest habit)."""
    monkeypatch.setenv("AUTORL_HOME", str(tmp_path / "autorl-home"))
    monkeypatch.chdir(tmp_path)


@pytest.fixture
def reach_dataset() -> OfflineDataset:
    return make_synthetic_dataset(task="FetchReachDense", n_episodes=8, seed=0)


@pytest.fixture
def push_dataset() -> OfflineDataset:
    return make_synthetic_dataset(task="FetchPushDense", n_episodes=8, seed=1)
