"""The global state–action clusterer (Algorithm 1, lines 2–3 and 6), fitted and applied in chunks.

SA_global is never materialised: episodes are walked in chunks of about ``chunk_size``
state–action pairs, each chunk is gathered, fed to ``MiniBatchKMeans.partial_fit`` (fit) or
``predict`` (assign), and dropped. Memory therefore stays at one chunk plus the centroids
whatever the dataset size (FetchSlide's 16 M transitions included). A chunk always holds whole
episodes, so per-episode distinct-cluster counts can be finished inside the chunk.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import numpy.typing as npt
from sklearn.cluster import MiniBatchKMeans
from tqdm.auto import tqdm

from autorl.distill._metrics import distinct_counts
from autorl.errors import DistillError

__all__ = [
    "assign_state_action_clusters",
    "episode_chunks",
    "fit_state_action_clusters",
    "gather_state_actions",
    "pair_rows",
]

IntArray = npt.NDArray[np.int64]


def pair_rows(starts: npt.ArrayLike, ends: npt.ArrayLike) -> IntArray:
    """Flat row indices of the pairs (s_t, a_t), t ≥ 1, of each episode in order (Algorithm 1, line 2).

    The first transition of every episode is skipped, as in Eq. 2 of the paper.

    Example:
        >>> pair_rows([0, 3], [3, 5]).tolist()
        [1, 2, 4]
    """
    s = np.asarray(starts, dtype=np.int64).reshape(-1) + 1
    n = np.maximum(np.asarray(ends, dtype=np.int64).reshape(-1) - s, 0)
    total = int(n.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.cumsum(n) - n
    return np.asarray(np.repeat(s - offsets, n) + np.arange(total, dtype=np.int64), dtype=np.int64)


def gather_state_actions(
    observations: npt.NDArray[np.generic], actions: npt.NDArray[np.generic], rows: IntArray
) -> npt.NDArray[np.float32]:
    """concat(s_t, a_t) for the given flat rows, as one float32 C-contiguous block."""
    ds, da = observations.shape[1], actions.shape[1]
    out = np.empty((rows.size, ds + da), dtype=np.float32)
    out[:, :ds] = observations[rows]
    out[:, ds:] = actions[rows]
    return out


def episode_chunks(pair_counts: npt.ArrayLike, chunk_size: int, *, first_at_least: int = 0) -> Iterator[slice]:
    """Consecutive slices of episodes whose pair totals reach ``chunk_size`` (the last may not).

    The first slice is grown until it holds ``max(chunk_size, first_at_least)`` pairs (or all).

    Example:
        >>> [(s.start, s.stop) for s in episode_chunks([2, 2, 2, 2, 1], 3)]
        [(0, 2), (2, 4), (4, 5)]
    """
    counts = np.asarray(pair_counts, dtype=np.int64).reshape(-1)
    csum = np.cumsum(counts)
    lo, done, need = 0, 0, max(chunk_size, first_at_least)
    n = counts.size
    while lo < n:
        # first episode index whose cumulative count reaches done + need
        hi = int(np.searchsorted(csum, done + need, side="left")) + 1
        hi = min(max(hi, lo + 1), n)
        yield slice(lo, hi)
        done = int(csum[hi - 1])
        lo, need = hi, chunk_size


def _pair_counts(starts: IntArray, ends: IntArray) -> IntArray:
    return np.asarray(np.maximum(ends - starts - 1, 0), dtype=np.int64)


def fit_state_action_clusters(
    observations: npt.NDArray[np.generic],
    actions: npt.NDArray[np.generic],
    starts: npt.ArrayLike,
    ends: npt.ArrayLike,
    *,
    k: int,
    seed: int,
    chunk_size: int,
    n_passes: int = 1,
    progress: bool = False,
) -> MiniBatchKMeans:
    """Fit ``MiniBatchKMeans(k)`` on SA_global by ``partial_fit`` over chunks (Algorithm 1, lines 2–3).

    Episodes are visited in the order given; the caller fixes that order (the orchestrator
    uses the episodes' content hashes, so the clustering does not depend on file order).
    Centroids are initialised by k-means++ on up to ``3·k`` pairs of the first chunk.

    Raises:
        DistillError: ``k`` exceeds the number of pairs with t ≥ 1.
    """
    s = np.asarray(starts, dtype=np.int64).reshape(-1)
    e = np.asarray(ends, dtype=np.int64).reshape(-1)
    counts = _pair_counts(s, e)
    total = int(counts.sum())
    if k > total:
        raise DistillError(
            f"DistillConfig.k: must be ≤ {total} (the state-action pairs with t ≥ 1 of the unique episodes), got {k}"
        )
    kmeans = MiniBatchKMeans(
        n_clusters=k,
        init="k-means++",
        n_init=1,
        init_size=3 * k,
        batch_size=chunk_size,
        compute_labels=False,
        random_state=seed,
    )
    with tqdm(total=total * n_passes, desc="distill: fit k-means", unit="pair", disable=not progress) as bar:
        for _ in range(n_passes):
            for sl in episode_chunks(counts, chunk_size, first_at_least=k):
                rows = pair_rows(s[sl], e[sl])
                if rows.size == 0:
                    continue
                kmeans.partial_fit(gather_state_actions(observations, actions, rows))
                bar.update(rows.size)
    return kmeans


def assign_state_action_clusters(
    kmeans: MiniBatchKMeans,
    observations: npt.NDArray[np.generic],
    actions: npt.NDArray[np.generic],
    starts: npt.ArrayLike,
    ends: npt.ArrayLike,
    *,
    chunk_size: int,
    progress: bool = False,
) -> IntArray:
    """|V_i|: distinct clusters visited by each episode's pairs, t ≥ 1, by chunked ``predict`` (line 6).

    Returns the counts (divide by k for SACo, line 7); an episode without pairs visits none.
    """
    s = np.asarray(starts, dtype=np.int64).reshape(-1)
    e = np.asarray(ends, dtype=np.int64).reshape(-1)
    counts = _pair_counts(s, e)
    k = int(kmeans.n_clusters)
    visited = np.zeros(s.size, dtype=np.int64)
    with tqdm(total=int(counts.sum()), desc="distill: assign clusters", unit="pair", disable=not progress) as bar:
        for sl in episode_chunks(counts, chunk_size):
            rows = pair_rows(s[sl], e[sl])
            if rows.size == 0:
                continue
            labels = kmeans.predict(gather_state_actions(observations, actions, rows))
            local = np.repeat(np.arange(sl.stop - sl.start, dtype=np.int64), counts[sl])
            visited[sl] = distinct_counts(labels, local, sl.stop - sl.start, k)
            bar.update(rows.size)
    return visited
