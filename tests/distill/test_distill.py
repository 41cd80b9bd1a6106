"""distill_dataset (autorl.distill._distill) end to end and its cache.

End to end: the worked example, α edges, ties, order invariance, the subset's bytes, d3rlpy.
The distilled-subset cache: keyed by the input fingerprint and every parameter (DESIGN.md §3).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import autorl.distill._distill as distill_module
from autorl.data import OfflineDataset, make_synthetic_dataset, save_dataset
from autorl.distill import DistillConfig, distill_cache_key, distill_dataset, hash_episodes
from autorl.errors import DistillError
from tests.distill.distill_helpers import Ep, build_dataset


def _run(ds: OfflineDataset, **fields: object) -> object:
    return distill_dataset(ds, DistillConfig(**fields), progress=False)  # type: ignore[arg-type]


# -- the worked example (see distill_helpers.six_episodes) -----------------------------------
#   unique = {0, 1, 4, 5}; TQ = −3, −1, −2, −4 → TQ_norm = 1/3, 1, 2/3, 0
#   k = 1: every SACo is 1/1 → constant → SACo_norm = 0
#   success = T, F, T, F → score = 4/3, 1, 5/3, 0 → ranking 4, 0 | 1, 5


def test_worked_example(six: OfflineDataset) -> None:
    r = distill_dataset(six, DistillConfig(alpha=0.5, k=1), progress=False)
    assert (r.n_input, r.n_short, r.n_duplicate, r.n_unique, r.n_selected) == (6, 1, 1, 4, 2)
    assert r.status == ("unique", "unique", "short", "duplicate", "unique", "unique")
    assert r.duplicate_of.tolist() == [-1, -1, -1, 0, -1, -1]
    np.testing.assert_array_equal(r.tq, [-3.0, -1.0, np.nan, np.nan, -2.0, -4.0])
    np.testing.assert_array_equal(r.saco, [1.0, 1.0, np.nan, np.nan, 1.0, 1.0])
    np.testing.assert_allclose(r.score, [4 / 3, 1.0, np.nan, np.nan, 5 / 3, 0.0])
    assert r.success.tolist() == [True, False, True, True, True, False]
    assert r.ranking.tolist() == [4, 0, 1, 5]
    assert r.selected_episode_indices.tolist() == [0, 4]
    assert r.dataset.n_episodes == 2


def test_successes_first_even_when_tq_weight_dominates(six: OfflineDataset) -> None:
    # w_tq = 10: ep1 (failure) scores 10 > ep0 (success) 1 + 10/3, yet ranks after every success
    r = distill_dataset(six, DistillConfig(alpha=0.75, k=1, w_tq=10.0), progress=False)
    assert r.ranking.tolist() == [4, 0, 1, 5]
    assert r.selected_episode_indices.tolist() == [0, 1, 4]


@pytest.mark.parametrize(
    ("alpha", "selected"),
    [(1.0, [0, 1, 4, 5]), (0.75, [0, 1, 4]), (0.5, [0, 4]), (0.49, [4]), (0.25, [4])],
)
def test_alpha_edges(six: OfflineDataset, alpha: float, selected: list[int]) -> None:
    r = distill_dataset(six, DistillConfig(alpha=alpha, k=1), progress=False)
    assert r.selected_episode_indices.tolist() == selected  # α = 1 keeps every unique episode


def test_alpha_that_keeps_nothing_is_an_error_naming_alpha(six: OfflineDataset) -> None:
    with pytest.raises(
        DistillError, match=r"^DistillConfig.alpha: must be ≥ 0.25 \(it keeps ⌊α·4⌋ = 0 of 4 unique episodes\), got 0.2"
    ):
        distill_dataset(six, DistillConfig(alpha=0.2, k=1), progress=False)


def test_k_beyond_the_pairs_is_an_error_naming_k(six: OfflineDataset) -> None:
    # unique episodes have 3 + 3 + 4 + 3 transitions → 2 + 2 + 3 + 2 = 9 pairs with t ≥ 1
    assert distill_dataset(six, DistillConfig(k=9), progress=False).n_unique == 4
    with pytest.raises(DistillError, match=r"^DistillConfig.k: must be ≤ 9 \(the state-action pairs"):
        distill_dataset(six, DistillConfig(k=10), progress=False)


def test_min_length_filters_before_dedupe(six: OfflineDataset) -> None:
    r = distill_dataset(six, DistillConfig(alpha=1.0, k=1, min_length=1), progress=False)
    assert r.n_short == 0 and r.n_unique == 5  # the one-step episode joins (and has SACo 0: no t ≥ 1 pair)
    assert r.saco[2] == 0.0
    r = distill_dataset(six, DistillConfig(alpha=1.0, k=1, min_length=4), progress=False)
    assert r.status == ("short", "short", "short", "short", "unique", "short")
    with pytest.raises(DistillError, match=r"^DistillConfig.min_length: must be ≤ 4 "):
        distill_dataset(six, DistillConfig(k=1, min_length=5), progress=False)


def test_discounted_tq(six: OfflineDataset) -> None:
    r = distill_dataset(six, DistillConfig(alpha=1.0, k=1, gamma=0.5), progress=False)
    assert r.tq[1] == -0.5 - 0.125 - 0.0625


def test_success_uses_tau(six: OfflineDataset) -> None:
    # failures end at distance 1.0 from the goal, successes at 0.01
    r = distill_dataset(six, DistillConfig(alpha=1.0, k=1, tau=1.5), progress=False)
    assert r.success.all()
    r = distill_dataset(six, DistillConfig(alpha=1.0, k=1, tau=0.001), progress=False)
    assert not r.success.any()


def test_ties_are_broken_by_content_hash_not_file_order() -> None:
    # two failures with equal TQ and SACo (k = 1) tie; ⌊0.7·3⌋ = 2 keeps one of them: the smaller MD5 wins
    eps = [Ep(rewards=[-1.0, -1.0], seed=1), Ep(rewards=[-1.0, -1.0], seed=2), Ep(rewards=[0.0, 0.0], seed=3)]
    ds = build_dataset(eps)
    digests = hash_episodes(ds.observations, ds.actions, ds.episode_starts, ds.episode_ends)
    winner = 0 if digests[0] < digests[1] else 1
    r = distill_dataset(ds, DistillConfig(alpha=0.7, k=1), progress=False)
    assert r.score[0] == r.score[1]
    assert r.selected_episode_indices.tolist() == [winner, 2]
    swapped = ds.select_episodes([1, 0, 2])
    r2 = distill_dataset(swapped, DistillConfig(alpha=0.7, k=1), progress=False)
    assert r2.selected_episode_indices.tolist() == [1 - winner, 2]


def _selected_digests(ds: OfflineDataset, indices: np.ndarray) -> set[str]:
    digests = hash_episodes(ds.observations, ds.actions, ds.episode_starts, ds.episode_ends)
    return {digests[i] for i in indices.tolist()}


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(4, 12),
    k=st.integers(1, 12),
    alpha=st.sampled_from([0.25, 0.5, 0.8, 1.0]),
    data=st.data(),
)
def test_selection_is_invariant_to_episode_order(seed: int, n: int, k: int, alpha: float, data: st.DataObject) -> None:
    base = make_synthetic_dataset(n_episodes=n, max_length=10, min_length=3, seed=seed)
    dups = data.draw(st.lists(st.integers(0, n - 1), max_size=3))
    ds = base.select_episodes(list(range(n)) + dups)  # with duplicated episodes
    perm = np.asarray(data.draw(st.permutations(range(ds.n_episodes))))
    shuffled = ds.select_episodes(perm)
    cfg = DistillConfig(alpha=alpha, k=k, chunk_size=16)
    a = distill_dataset(ds, cfg, progress=False)
    b = distill_dataset(shuffled, cfg, progress=False)
    assert a.n_unique == b.n_unique and a.n_selected == b.n_selected
    assert _selected_digests(ds, a.selected_episode_indices) == _selected_digests(shuffled, b.selected_episode_indices)
    kept_a = np.array([s == "unique" for s in a.status])
    kept_b = np.array([s == "unique" for s in b.status])[np.argsort(perm)]
    both = kept_a & kept_b  # the same copy of an episode was kept in both files
    np.testing.assert_array_equal(a.saco[both], b.saco[np.argsort(perm)][both])
    np.testing.assert_array_equal(a.score[both], b.score[np.argsort(perm)][both])
    # SACo ∈ [0, 1] on the real pipeline too
    assert np.all((a.saco[kept_a] >= 0) & (a.saco[kept_a] <= 1))


def test_kept_episodes_are_byte_identical_and_load_in_d3rlpy(tmp_path: Path) -> None:
    import d3rlpy

    ds = make_synthetic_dataset(n_episodes=16, seed=7)
    r = distill_dataset(ds, DistillConfig(alpha=0.5, k=10), progress=False)
    path = tmp_path / "subset.h5"
    save_dataset(r.dataset, path)
    with open(path, "rb") as fh:
        episodes = d3rlpy.dataset.io.load_v1(fh)
    assert len(episodes) == r.n_selected == 8
    s, e = ds.episode_starts, ds.episode_ends
    for j, (i, episode) in enumerate(zip(r.selected_episode_indices.tolist(), episodes, strict=True)):
        rows = slice(s[i], e[i])
        assert episode.observations.tobytes() == ds.observations[rows].tobytes()
        assert episode.actions.tobytes() == ds.actions[rows].tobytes()
        assert episode.rewards.reshape(-1).tobytes() == ds.rewards[rows].tobytes()
        assert episode.terminated == bool(ds.terminals[e[i] - 1])
        sub_rows = slice(r.dataset.episode_starts[j], r.dataset.episode_ends[j])
        for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
            assert getattr(r.dataset, name)[sub_rows].tobytes() == getattr(ds, name)[rows].tobytes(), name
        assert r.dataset.final_observations[j].tobytes() == ds.final_observations[i].tobytes()
        assert r.dataset.episode_behaviour[j] == ds.episode_behaviour[i]


def test_subset_metadata_records_provenance() -> None:
    ds = make_synthetic_dataset(n_episodes=8, seed=0)
    cfg = DistillConfig(alpha=0.5, k=4, seed=3)
    r = distill_dataset(ds, cfg, progress=False)
    extra = r.dataset.metadata.extra["distill"]
    assert extra["source_fingerprint"] == ds.fingerprint() == r.source_fingerprint
    assert extra["config"] == cfg.to_dict()
    assert extra["cache_key"] == r.cache_key
    assert r.dataset.metadata.task == ds.metadata.task
    assert r.dataset.metadata.behaviour_policy == ds.metadata.behaviour_policy
    assert r.subset_fingerprint == r.dataset.fingerprint()


def test_to_dict_is_json_with_nulls_for_dropped_episodes(six: OfflineDataset) -> None:
    d = distill_dataset(six, DistillConfig(alpha=0.5, k=1), progress=False).to_dict()
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    assert back["tq"][2] is None and back["score"][3] is None
    assert back["duplicate_of"] == [None, None, None, 0, None, None]
    assert len(back["tq"]) == len(back["saco"]) == len(back["success"]) == len(back["score"]) == 6


def test_progress_bars_go_to_stderr(six: OfflineDataset, capsys: pytest.CaptureFixture[str]) -> None:
    distill_dataset(six, DistillConfig(k=2), progress=True)
    captured = capsys.readouterr()
    assert "distill: fit k-means" in captured.err
    assert captured.out == ""


def test_an_inconsistent_input_is_a_dataset_error(six: OfflineDataset) -> None:
    from dataclasses import replace

    from autorl.errors import DatasetError

    timeouts = six.timeouts.copy()
    timeouts[-1] = 0.0  # the last transitions end no episode
    with pytest.raises(DatasetError, match="ends no episode"):
        distill_dataset(replace(six, timeouts=timeouts), DistillConfig(k=1), progress=False)


# -- the cache ------------------------------------------------------------------------------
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
