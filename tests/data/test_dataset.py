"""Dataset format: round trip, d3rlpy compatibility, fingerprint, and every bad-input case."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from autorl.data import OfflineDataset, load_dataset, make_synthetic_dataset, save_dataset, summarize_dataset
from autorl.errors import DatasetError


def test_round_trip_keeps_arrays_and_fingerprint(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    path = tmp_path / "d.h5"
    fp = save_dataset(reach_dataset, path)
    loaded = load_dataset(path)
    assert loaded.fingerprint() == fp == reach_dataset.fingerprint()
    np.testing.assert_array_equal(loaded.observations, reach_dataset.observations)
    np.testing.assert_array_equal(loaded.final_observations, reach_dataset.final_observations)
    assert loaded.metadata == reach_dataset.metadata


def test_d3rlpy_loads_the_file_directly(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    import d3rlpy

    path = tmp_path / "d.h5"
    save_dataset(reach_dataset, path)
    with open(path, "rb") as fh:
        episodes = d3rlpy.dataset.io.load_v1(fh)
    assert len(episodes) == reach_dataset.n_episodes
    assert [e.terminated for e in episodes] == list(reach_dataset.episode_success)
    assert sum(e.size() for e in episodes) == reach_dataset.n_transitions
    buffer = d3rlpy.dataset.ReplayBuffer(d3rlpy.dataset.InfiniteBuffer(), episodes=episodes)
    assert buffer.transition_count > 0


def test_fingerprint_changes_with_any_array_or_metadata(reach_dataset: OfflineDataset) -> None:
    base = reach_dataset.fingerprint()
    rewards = reach_dataset.rewards.copy()
    rewards[0] += 1e-3
    assert replace(reach_dataset, rewards=rewards).fingerprint() != base
    assert reach_dataset.with_metadata(seed=99).fingerprint() != base


def test_episode_structure(reach_dataset: OfflineDataset) -> None:
    ends = reach_dataset.episode_ends
    assert ends[-1] == reach_dataset.n_transitions
    assert (reach_dataset.episode_lengths > 0).all()
    np.testing.assert_allclose(reach_dataset.episode_returns.sum(), reach_dataset.rewards.sum(), rtol=1e-5)


def test_select_episodes_is_byte_identical(reach_dataset: OfflineDataset) -> None:
    sub = reach_dataset.select_episodes([3, 1])
    s, e = reach_dataset.episode_starts, reach_dataset.episode_ends
    n3 = e[3] - s[3]
    assert sub.observations[:n3].tobytes() == reach_dataset.observations[s[3] : e[3]].tobytes()
    assert sub.n_episodes == 2


def test_summary_counts(reach_dataset: OfflineDataset) -> None:
    summary = summarize_dataset(reach_dataset)
    assert summary.episodes == 8
    assert summary.behaviour_mix == {"expert": 4, "medium-expert": 4}
    assert 0.0 <= summary.success_rate <= 1.0


# -- bad input: each gives a one-line DatasetError naming the file --------------------------
def _write(tmp_path: Path, ds: OfflineDataset, **overrides: np.ndarray) -> Path:
    """Write ``ds`` bypassing validation, then overwrite raw arrays (simulating a bad producer)."""
    path = tmp_path / "bad.h5"
    good = tmp_path / "good.h5"
    save_dataset(ds, good)
    with h5py.File(good, "r") as src, h5py.File(path, "w") as dst:
        for key in src:
            src.copy(key, dst)
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        for key, value in overrides.items():
            del dst[key]
            dst.create_dataset(key, data=value)
    return path


def _assert_error(path: Path, *fragments: str) -> None:
    with pytest.raises(DatasetError) as info:
        load_dataset(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    for f in fragments:
        assert f in msg


def test_empty_dataset(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    empty = np.zeros((0,), np.float32)
    path = _write(
        tmp_path,
        reach_dataset,
        observations=np.zeros((0, 16), np.float32),
        actions=np.zeros((0, 4), np.float32),
        rewards=empty,
        terminals=empty,
        timeouts=empty,
    )
    _assert_error(path, "empty")


def test_mismatched_lengths(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    path = _write(tmp_path, reach_dataset, rewards=reach_dataset.rewards[:-1])
    _assert_error(path, "lengths differ", "rewards")


def test_nan_and_inf(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    obs = reach_dataset.observations.copy()
    obs[5, 2] = np.nan
    _assert_error(_write(tmp_path, reach_dataset, observations=obs), "NaN or inf", "observations", "row 5")
    act = reach_dataset.actions.copy()
    act[7, 0] = np.inf
    _assert_error(_write(tmp_path, reach_dataset, actions=act), "NaN or inf", "actions")


def test_terminal_and_timeout_both_set(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    term = reach_dataset.terminals.copy()
    term[np.flatnonzero(reach_dataset.timeouts)[0]] = 1.0
    _assert_error(_write(tmp_path, reach_dataset, terminals=term), "terminal and timeout both set")


def test_observation_width_mismatch(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    obs = np.concatenate([reach_dataset.observations, np.zeros((reach_dataset.n_transitions, 1), np.float32)], 1)
    _assert_error(_write(tmp_path, reach_dataset, observations=obs), "observation width", "FetchReachDense")


def test_truncated_file(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    good = tmp_path / "good.h5"
    save_dataset(reach_dataset, good)
    data = good.read_bytes()
    path = tmp_path / "truncated.h5"
    path.write_bytes(data[: len(data) // 2])
    _assert_error(path)


def test_not_hdf5(tmp_path: Path) -> None:
    path = tmp_path / "notes.h5"
    path.write_text("this is not HDF5\n")
    _assert_error(path, "HDF5")


def test_unknown_task(tmp_path: Path) -> None:
    ds = make_synthetic_dataset(n_episodes=3)
    path = tmp_path / "d.h5"
    save_dataset(ds, path)
    with h5py.File(path, "r+") as h5:
        h5.attrs["autorl_metadata"] = str(h5.attrs["autorl_metadata"]).replace("FetchReachDense", "FetchFooDense")
    _assert_error(path, "unknown task")


def test_missing_file(tmp_path: Path) -> None:
    _assert_error(tmp_path / "nope.h5", "no such dataset file")


def test_modified_content_fails_fingerprint(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    rew = reach_dataset.rewards.copy()
    rew[0] -= 0.5
    _assert_error(_write(tmp_path, reach_dataset, rewards=rew), "fingerprint")


def test_save_refuses_invalid_and_leaves_nothing(tmp_path: Path, reach_dataset: OfflineDataset) -> None:
    bad = replace(reach_dataset, rewards=reach_dataset.rewards[:-1])
    path = tmp_path / "out.h5"
    with pytest.raises(DatasetError):
        save_dataset(bad, path)
    assert list(tmp_path.iterdir()) == []


# -- bad input written by other producers: a wrong kind of HDF5 object or value, named by field --
def _edited(tmp_path: Path, ds: OfflineDataset, edit: Callable[[h5py.File], None]) -> Path:
    """A copy of ``ds``'s file with ``edit`` applied to the raw HDF5 (keeps the stored fingerprint)."""
    path = _write(tmp_path, ds)
    with h5py.File(path, "r+") as h5:
        edit(h5)
    return path


def _replace(name: str, value: Any) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        del h5[name]
        h5.create_dataset(name, data=value)

    return edit


def _group(name: str) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        del h5[name]
        h5.create_group(name).create_dataset("x", data=np.zeros(3))

    return edit


def _metadata(**changes: Any) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        meta = json.loads(str(h5.attrs["autorl_metadata"]))
        meta.update(changes)
        h5.attrs["autorl_metadata"] = json.dumps(meta)

    return edit


def _behaviour(value: Any, dtype: Any) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        arr = np.asarray(h5["autorl/episode_behaviour"][()]).astype(dtype)
        arr[1] = value
        del h5["autorl/episode_behaviour"]
        h5.create_dataset("autorl/episode_behaviour", data=arr)

    return edit


READ_LAYOUT = {"observation": [0, 10], "achieved_goal": [10, 13], "desired_goal": [13, 16]}


@pytest.mark.parametrize(
    ("edit", "fragments"),
    [
        (_replace("rewards", np.float32(1.0)), ["rewards: must be an array with one entry per transition, got a 0-d"]),
        (_replace("observations", np.float32(0.0)), ["observations: must be an array", "0-d"]),
        (_replace("terminals", np.array([b"yes", b"no"])), ["terminals: must hold numbers, got dtype |S3"]),
        (_replace("actions", np.array(["a", "b"], dtype=h5py.string_dtype())), ["actions: must hold numbers"]),
        (_group("observations"), ["observations: must be an array, found an HDF5 group"]),
        (_group("autorl/final_observations"), ["autorl/final_observations: must be an array, found an HDF5 group"]),
        (_group("autorl"), ["autorl/final_observations: missing"]),
        (_metadata(layout=[[0, 10], [10, 13], [13, 16]]), ["metadata.layout: must be a mapping"]),
        (
            _metadata(layout={**READ_LAYOUT, "observation": [0, 10, 3]}),
            ["metadata.layout.observation: must be [start, stop] (two integers), got [0, 10, 3]"],
        ),
        (_metadata(layout={**READ_LAYOUT, "observation": 10}), ["metadata.layout.observation: must be [start, stop]"]),
        (
            _metadata(layout={**READ_LAYOUT, "desired_goal": [13, 17]}),
            ["metadata.layout: must be", "for FetchReachDense", "[13, 17]"],
        ),
        (_metadata(layout={"observation": [0, 10]}), ["metadata.layout: must have the keys"]),
        (_behaviour(7, np.int16), ["autorl/episode_behaviour: must index metadata.behaviours", "got 7 at episode 1"]),
        (_behaviour(-1, np.int16), ["autorl/episode_behaviour", "got -1 at episode 1"]),
        (_behaviour(65536, np.int64), ["autorl/episode_behaviour", "got 65536 at episode 1"]),  # wrapped to 0 before
        (_behaviour(0.5, np.float32), ["autorl/episode_behaviour: must hold integers, got dtype float32"]),
        (_metadata(behaviours="expert"), ["metadata.behaviours: must be a list of labels"]),
    ],
)
def test_malformed_fields_are_named(
    tmp_path: Path, reach_dataset: OfflineDataset, edit: Callable[[h5py.File], None], fragments: list[str]
) -> None:
    _assert_error(_edited(tmp_path, reach_dataset, edit), *fragments)
