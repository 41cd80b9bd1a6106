"""dataset.fingerprint: a spec names the dataset it must run on (e.g. one committed beside it)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest

from autorl.data import load_dataset
from autorl.errors import ConfigError, DatasetError, SpecError
from autorl.run import CollectConfig, DatasetRef, ensure_dataset


def test_the_named_dataset_loads_and_another_is_refused(reach_h5: Path, tmp_path: Path) -> None:
    fp = load_dataset(reach_h5).fingerprint()
    assert ensure_dataset(DatasetRef(path=str(reach_h5), task="FetchReachDense", fingerprint=fp)).fingerprint() == fp
    with pytest.raises(DatasetError, match=r"is not the dataset dataset\.fingerprint names.*git checkout"):
        ensure_dataset(DatasetRef(path=str(reach_h5), task="FetchReachDense", fingerprint="0" * 64))


def test_a_collection_that_differs_from_the_fingerprint_is_refused(tmp_path: Path) -> None:
    collect = CollectConfig(behaviour="scripted", episodes=4, seed=0, workers=1)
    path = tmp_path / "d.h5"
    made = ensure_dataset(DatasetRef(path=str(path), task="FetchReachDense", collect=collect), progress=False)
    fp = made.fingerprint()
    again = tmp_path / "again.h5"  # collected anew from the same settings: the same dataset
    same = ensure_dataset(
        DatasetRef(path=str(again), task="FetchReachDense", collect=collect, fingerprint=fp), progress=False
    )
    assert same.fingerprint() == fp
    other = CollectConfig(behaviour="scripted", episodes=4, seed=1, workers=1)
    with pytest.raises(DatasetError, match="was collected here but differs"):
        ensure_dataset(
            DatasetRef(path=str(tmp_path / "o.h5"), task="FetchReachDense", collect=other, fingerprint=fp),
            progress=False,
        )


def test_bad_fingerprints_are_refused_where_they_are_written(spec_data: Any, reach_h5: Path, tmp_path: Path) -> None:
    from autorl.study import parse_spec

    with pytest.raises(ConfigError, match="fingerprint"):
        DatasetRef(path="x.h5", task="FetchReachDense", fingerprint="ABC")
    with pytest.raises(SpecError, match=r"dataset\.fingerprint"):
        parse_spec({**spec_data(), "dataset": {"path": str(reach_h5), "fingerprint": "not-hex"}})
    fp = load_dataset(reach_h5).fingerprint()
    spec = parse_spec({**spec_data(), "dataset": {"path": str(reach_h5), "fingerprint": fp}})
    assert spec.dataset_ref.fingerprint == fp
    copy = tmp_path / "copy.h5"
    shutil.copy(reach_h5, copy)  # the same bytes elsewhere: the same dataset
    assert ensure_dataset(DatasetRef(path=str(copy), task="FetchReachDense", fingerprint=fp)).fingerprint() == fp
