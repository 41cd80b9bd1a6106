"""Per-episode metrics of Algorithm 1: hashes, TQ, SACo, success, normalisation and score.

Pure numpy: every function takes flat arrays plus episode boundaries (``starts``/``ends``,
``ends`` exclusive, as :class:`autorl.data.OfflineDataset` gives them) and returns one value
per episode. No files, no global state.
"""

from __future__ import annotations

import hashlib

import numpy as np
import numpy.typing as npt

from autorl.errors import DistillError

__all__ = [
    "combined_score",
    "episode_success",
    "find_duplicates",
    "hash_episodes",
    "minmax_normalize",
    "state_action_coverage",
    "trajectory_quality",
]

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def _bounds(starts: npt.ArrayLike, ends: npt.ArrayLike) -> tuple[IntArray, IntArray]:
    s = np.asarray(starts, dtype=np.int64).reshape(-1)
    e = np.asarray(ends, dtype=np.int64).reshape(-1)
    if s.shape != e.shape:
        raise DistillError(f"starts has {s.size} entries but ends has {e.size}")
    if np.any(e < s):
        raise DistillError("an episode ends before it starts (ends < starts)")
    return s, e


def hash_episodes(
    observations: npt.NDArray[np.generic],
    actions: npt.NDArray[np.generic],
    starts: npt.ArrayLike,
    ends: npt.ArrayLike,
) -> list[str]:
    """MD5 hex digest of each episode's observation bytes followed by its action bytes.

    Implements the hash of ``DeduplicateEpisodes`` (Algorithm 1, line 1; Section 4.2: "MD5
    checksums computed from concatenated observations and actions"). Rewards and flags are not
    hashed, as in the paper.

    Example:
        >>> obs = np.zeros((4, 2), np.float32); act = np.ones((4, 1), np.float32)
        >>> a, b = hash_episodes(obs, act, [0, 2], [2, 4])
        >>> a == b
        True
    """
    s, e = _bounds(starts, ends)
    obs = np.ascontiguousarray(observations)
    act = np.ascontiguousarray(actions)
    digests = []
    for lo, hi in zip(s.tolist(), e.tolist(), strict=True):
        h = hashlib.md5(usedforsecurity=False)
        h.update(obs[lo:hi].data)
        h.update(act[lo:hi].data)
        digests.append(h.hexdigest())
    return digests


def find_duplicates(hashes: list[str]) -> IntArray:
    """For each episode, the index of the first earlier episode with the same hash, else -1.

    The first occurrence (in the given order) is the one kept (Algorithm 1, line 1).

    Example:
        >>> find_duplicates(["a", "b", "a", "a"]).tolist()
        [-1, -1, 0, 0]
    """
    first: dict[str, int] = {}
    out = np.full(len(hashes), -1, dtype=np.int64)
    for i, h in enumerate(hashes):
        j = first.setdefault(h, i)
        if j != i:
            out[i] = j
    return out


def trajectory_quality(
    rewards: npt.ArrayLike, starts: npt.ArrayLike, ends: npt.ArrayLike, *, gamma: float = 1.0
) -> FloatArray:
    """TQ_i = Σ_{t=0}^{T_i−1} γ^t r_{i,t} per episode, in float64 (Algorithm 1, line 5; Eq. 1).

    ``gamma=1.0`` (the paper's choice) gives the undiscounted return. An empty episode has TQ 0.

    Example:
        >>> trajectory_quality([1.0, 2.0, 3.0], [0, 1], [1, 3]).tolist()
        [1.0, 5.0]
        >>> trajectory_quality([1.0, 2.0, 3.0], [0, 1], [1, 3], gamma=0.5).tolist()
        [1.0, 3.5]
    """
    if not (0.0 < gamma <= 1.0):
        raise DistillError(f"gamma={gamma!r}: must be in (0, 1]")
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    s, e = _bounds(starts, ends)
    lengths = e - s
    if s.size and (s.min() < 0 or e.max() > r.size):
        raise DistillError(f"episode bounds exceed the {r.size} rewards")
    offsets = np.cumsum(lengths) - lengths
    # Sum each episode on its own (reduceat over its rows), never as differences of one long
    # cumulative sum: equal episodes then get bit-equal TQ wherever they sit in the file.
    if s.size and s[0] == 0 and e[-1] == r.size and np.all(s[1:] == e[:-1]):
        values = r  # the episodes tile the array in order: no gather needed
    else:
        values = r[_rows_of(s, lengths)]
    if gamma != 1.0:
        t = np.arange(values.size, dtype=np.int64) - np.repeat(offsets, lengths)
        values = values * np.power(gamma, t)
    out = np.zeros(s.size, dtype=np.float64)
    nonempty = lengths > 0
    if np.any(nonempty):
        out[nonempty] = np.add.reduceat(values, offsets[nonempty])
    return out


def _rows_of(starts: IntArray, lengths: IntArray) -> IntArray:
    """Concatenated ``arange(start, start + length)`` for every episode, vectorised."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.cumsum(lengths) - lengths
    rows: IntArray = np.repeat(starts - offsets, lengths) + np.arange(total, dtype=np.int64)
    return rows


def state_action_coverage(labels: npt.ArrayLike, episode_ids: npt.ArrayLike, n_episodes: int, k: int) -> FloatArray:
    """SACo_i = |V_i| / k: distinct cluster labels per episode over k (Algorithm 1, lines 6–7; Eq. 4).

    Args:
        labels: cluster index in ``[0, k)`` of each state–action pair.
        episode_ids: episode index in ``[0, n_episodes)`` of each pair (any order).
        n_episodes: number of episodes; an episode with no pairs gets SACo 0.
        k: number of clusters.

    Example:
        >>> state_action_coverage([0, 0, 1, 2, 2], [0, 0, 0, 1, 1], 3, 4).tolist()
        [0.5, 0.25, 0.0]
    """
    if k < 1:
        raise DistillError(f"k={k!r}: must be an integer ≥ 1")
    return distinct_counts(labels, episode_ids, n_episodes, k).astype(np.float64) / float(k)


def distinct_counts(labels: npt.ArrayLike, episode_ids: npt.ArrayLike, n_episodes: int, k: int) -> IntArray:
    """|V_i|: the number of distinct labels per episode (the numerator of SACo)."""
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    ep = np.asarray(episode_ids, dtype=np.int64).reshape(-1)
    if lab.shape != ep.shape:
        raise DistillError(f"labels has {lab.size} entries but episode_ids has {ep.size}")
    if lab.size and (lab.min() < 0 or lab.max() >= k):
        raise DistillError(f"cluster labels must lie in [0, {k})")
    if ep.size and (ep.min() < 0 or ep.max() >= n_episodes):
        raise DistillError(f"episode ids must lie in [0, {n_episodes})")
    pairs = np.unique(ep * np.int64(k) + lab)
    return np.bincount(pairs // np.int64(k), minlength=n_episodes).astype(np.int64)


def episode_success(
    final_observations: npt.ArrayLike,
    *,
    achieved_goal: tuple[int, int],
    desired_goal: tuple[int, int],
    tau: float,
) -> BoolArray:
    """success_i = 1[‖s_{T_i}^achieved − s_{T_i}^desired‖₂ ≤ τ] (Algorithm 1, line 8).

    Args:
        final_observations: ``(n_episodes, state_size)``: the state after each episode's last
            action (``OfflineDataset.final_observations``).
        achieved_goal: ``[start, stop)`` of the achieved goal in the flat state (task layout).
        desired_goal: ``[start, stop)`` of the desired goal.
        tau: threshold, > 0.

    Example:
        >>> fo = np.array([[0.0, 0.0, 0.03, 0.04], [0.0, 0.0, 0.1, 0.0]])
        >>> episode_success(fo, achieved_goal=(0, 2), desired_goal=(2, 4), tau=0.05).tolist()
        [True, False]
    """
    if not (np.isfinite(tau) and tau > 0):
        raise DistillError(f"tau={tau!r}: must be a finite number > 0")
    fo = np.asarray(final_observations, dtype=np.float64)
    if fo.ndim != 2:
        raise DistillError(f"final_observations must be 2-D (episodes × state), got shape {fo.shape}")
    (a0, a1), (d0, d1) = achieved_goal, desired_goal
    if a1 - a0 != d1 - d0 or a1 <= a0 or max(a1, d1) > fo.shape[1] or min(a0, d0) < 0:
        raise DistillError(
            f"goal slices achieved_goal={list(achieved_goal)} desired_goal={list(desired_goal)} "
            f"do not fit a state of width {fo.shape[1]}"
        )
    dist = np.linalg.norm(fo[:, a0:a1] - fo[:, d0:d1], axis=1)
    return np.asarray(dist <= tau, dtype=np.bool_)


def minmax_normalize(values: npt.ArrayLike) -> FloatArray:
    """(x − min) / (max − min) (Algorithm 1, lines 10–11; Eqs. 5–6); a constant column gives 0.

    Example:
        >>> minmax_normalize([2.0, 4.0, 3.0]).tolist()
        [0.0, 1.0, 0.5]
        >>> minmax_normalize([7.0, 7.0]).tolist()
        [0.0, 0.0]
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0:
        return x.copy()
    if not np.all(np.isfinite(x)):
        raise DistillError("cannot min-max normalise non-finite values (NaN or inf)")
    lo, hi = float(x.min()), float(x.max())
    span = hi - lo
    if span == 0.0:
        return np.zeros_like(x)
    return np.clip((x - lo) / span, 0.0, 1.0)


def combined_score(
    tq_norm: npt.ArrayLike, saco_norm: npt.ArrayLike, success: npt.ArrayLike, *, w_tq: float, w_saco: float
) -> FloatArray:
    """Score_i = w_TQ·TQ_i^norm + w_SACo·SACo_i^norm + 1[success_i] (Algorithm 1, line 12; Eq. 7).

    Example:
        >>> combined_score([0.0, 1.0], [0.5, 0.0], [True, False], w_tq=1.0, w_saco=2.0).tolist()
        [2.0, 1.0]
    """
    tq = np.asarray(tq_norm, dtype=np.float64).reshape(-1)
    sa = np.asarray(saco_norm, dtype=np.float64).reshape(-1)
    su = np.asarray(success, dtype=np.bool_).reshape(-1)
    if not (tq.shape == sa.shape == su.shape):
        raise DistillError(f"tq_norm, saco_norm and success differ in length ({tq.size}, {sa.size}, {su.size})")
    return np.asarray(w_tq * tq + w_saco * sa + su.astype(np.float64), dtype=np.float64)
