"""Chunked clustering (Algorithm 1, lines 2–3, 6): t ≥ 1 pairs only, bounded chunks, same counts as one shot."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from sklearn.cluster import MiniBatchKMeans

import autorl.distill._clusters as clusters
from autorl.data import make_synthetic_dataset
from autorl.distill import assign_state_action_clusters, fit_state_action_clusters, pair_rows
from autorl.distill._clusters import episode_chunks
from autorl.errors import DistillError


def test_pair_rows_skip_each_episodes_first_step() -> None:
    assert pair_rows([0, 3, 5, 6], [3, 5, 6, 9]).tolist() == [1, 2, 4, 7, 8]
    assert pair_rows([], []).tolist() == []


def test_chunks_cover_every_episode_once_and_grow_the_first() -> None:
    counts = [5, 1, 1, 1, 7, 2, 0, 3]
    chunks = list(episode_chunks(counts, 3, first_at_least=8))
    covered = [i for c in chunks for i in range(c.start, c.stop)]
    assert covered == list(range(len(counts)))
    sums = [sum(counts[c]) for c in chunks]
    assert sums[0] >= 8
    assert all(s >= 3 for s in sums[:-1])


class _Recording(MiniBatchKMeans):  # type: ignore[misc]
    sizes: list[int] = []  # noqa: RUF012

    def partial_fit(self, X: Any, y: Any = None, sample_weight: Any = None) -> Any:
        _Recording.sizes.append(int(X.shape[0]))
        return super().partial_fit(X, y, sample_weight)


def test_fit_feeds_bounded_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    ds = make_synthetic_dataset(n_episodes=30, max_length=12, seed=4)
    _Recording.sizes = []
    monkeypatch.setattr(clusters, "MiniBatchKMeans", _Recording)
    s, e = ds.episode_starts, ds.episode_ends
    fit_state_action_clusters(ds.observations, ds.actions, s, e, k=5, seed=0, chunk_size=20, n_passes=2)
    longest = int((e - s).max()) - 1
    assert sum(_Recording.sizes) == 2 * int((e - s - 1).sum())  # every pair t ≥ 1, twice
    assert max(_Recording.sizes) <= 20 + longest  # a chunk overshoots by less than one episode
    assert len(_Recording.sizes) > 4


def test_chunked_assignment_equals_one_shot_predict() -> None:
    ds = make_synthetic_dataset(n_episodes=20, max_length=15, seed=2)
    s, e = ds.episode_starts, ds.episode_ends
    km = fit_state_action_clusters(ds.observations, ds.actions, s, e, k=6, seed=1, chunk_size=16)
    visited = assign_state_action_clusters(km, ds.observations, ds.actions, s, e, chunk_size=7)
    rows = pair_rows(s, e)
    labels = km.predict(np.concatenate([ds.observations[rows], ds.actions[rows]], axis=1))
    ep_of_row = np.repeat(np.arange(s.size), e - s - 1)
    expected = [len(set(labels[ep_of_row == i].tolist())) for i in range(s.size)]
    assert visited.tolist() == expected


def test_the_first_transition_is_not_clustered() -> None:
    # t ≥ 1 pairs sit on three points A, B, C; every t = 0 pair sits far away at D.
    # With k = 3 the clusters are exactly A, B, C only if D is left out (line 2).
    d = 20
    a, b, c, far = np.zeros(d), np.eye(d)[0] * 10, np.eye(d)[1] * 10, np.eye(d)[2] * 100
    episodes = [[far, a, a, b], [far, c, c], [far, a, b, c]]
    sa = np.concatenate([np.stack(ep) for ep in episodes]).astype(np.float32)
    lengths = np.array([len(ep) for ep in episodes])
    ends = np.cumsum(lengths)
    starts = ends - lengths
    obs, act = sa[:, :16], sa[:, 16:]
    km = fit_state_action_clusters(obs, act, starts, ends, k=3, seed=0, chunk_size=100)
    visited = assign_state_action_clusters(km, obs, act, starts, ends, chunk_size=100)
    assert visited.tolist() == [2, 1, 3]  # SACo = 2/3, 1/3, 1


def test_k_larger_than_the_pairs_is_rejected() -> None:
    ds = make_synthetic_dataset(n_episodes=2, max_length=5, min_length=5, seed=0)
    with pytest.raises(DistillError, match=r"^DistillConfig.k: must be ≤ 8 \(the state-action pairs"):
        fit_state_action_clusters(
            ds.observations, ds.actions, ds.episode_starts, ds.episode_ends, k=9, seed=0, chunk_size=4
        )
