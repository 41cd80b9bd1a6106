"""The distilled-subset cache: keyed by the input fingerprint and every parameter (DESIGN.md §3)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import autorl.distill._distill as distill_module
from autorl.data import OfflineDataset, make_synthetic_dataset
from autorl.distill import DistillConfig, distill_cache_key, distill_dataset


@pytest.fixture
def ds() -> OfflineDataset:
    return make_synthetic_dataset(n_episodes=12, seed=5)


def test_second_identical_call_loads_instead_of_recomputing(
    ds: OfflineDataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = DistillConfig(alpha=0.5, k=6)
    first = distill_dataset(ds, cfg, cache_dir=tmp_path, progress=False)
    assert not first.from_cache
    entry = tmp_path / first.cache_key
    assert (entry / "subset.h5").is_file() and (entry / "result.json").is_file()

    def boom(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("recomputed although cached")

    monkeypatch.setattr(distill_module, "fit_state_action_clusters", boom)
    second = distill_dataset(ds, cfg, cache_dir=tmp_path, progress=False)
    assert second.from_cache
    assert second.cache_key == first.cache_key
    np.testing.assert_array_equal(second.selected_episode_indices, first.selected_episode_indices)
    for name in ("tq", "saco", "score", "success", "ranking", "duplicate_of"):
        np.testing.assert_array_equal(getattr(second, name), getattr(first, name))
    assert second.status == first.status
    assert second.dataset.fingerprint() == first.dataset.fingerprint() == first.subset_fingerprint
    assert second.to_dict() | {"from_cache": False} == first.to_dict()


def test_without_cache_dir_nothing_is_written(ds: OfflineDataset, tmp_path: Path) -> None:
    distill_dataset(ds, DistillConfig(k=4), progress=False)  # cwd and $AUTORL_HOME are under tmp_path
    assert list(tmp_path.rglob("*")) == []


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("alpha", 0.6),
        ("k", 5),
        ("w_tq", 0.5),
        ("w_saco", 2.0),
        ("tau", 0.01),
        ("min_length", 3),
        ("gamma", 0.99),
        ("seed", 1),
        ("chunk_size", 1024),
        ("n_passes", 2),
    ],
)
def test_every_parameter_changes_the_key(field: str, value: Any) -> None:
    base = DistillConfig(k=4)
    assert distill_cache_key("fp", base) != distill_cache_key("fp", dataclasses.replace(base, **{field: value}))


def test_the_input_fingerprint_changes_the_key(ds: OfflineDataset) -> None:
    cfg = DistillConfig(k=4)
    other = ds.with_metadata(seed=123)
    assert distill_cache_key(ds.fingerprint(), cfg) != distill_cache_key(other.fingerprint(), cfg)
    assert distill_cache_key(ds.fingerprint(), cfg) == distill_cache_key(ds.fingerprint(), DistillConfig(k=4))


def test_a_damaged_entry_is_recomputed(ds: OfflineDataset, tmp_path: Path) -> None:
    cfg = DistillConfig(k=4)
    first = distill_dataset(ds, cfg, cache_dir=tmp_path, progress=False)
    (tmp_path / first.cache_key / "subset.h5").write_bytes(b"not hdf5")
    with pytest.warns(UserWarning, match="damaged distill cache entry"):
        again = distill_dataset(ds, cfg, cache_dir=tmp_path, progress=False)
    assert not again.from_cache
    assert again.subset_fingerprint == first.subset_fingerprint
    assert distill_dataset(ds, cfg, cache_dir=tmp_path, progress=False).from_cache  # repaired
