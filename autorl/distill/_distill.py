"""Algorithm 1 end to end: :func:`distill_dataset` and its cached :class:`DistillResult`.

The orchestration only wires the pure pieces together (metrics, chunked clustering, ranking)
and owns the cache. Two choices make the result a function of the episodes' *contents*, not
of the order they happen to sit in the file:

* the unique episodes are visited in ascending order of their MD5 digest when the clusterer is
  fitted (which also shuffles expert and medium episodes into every mini-batch);
* ties in (success, score) are broken by the same digest.

Permuting the input episodes therefore selects the same episodes (mapped through the
permutation); only which copy of a duplicated episode is kept can change (the first one in
file order is kept).

Per-episode outputs are in the input file's episode order. Episodes dropped before scoring
(shorter than ``min_length``, or duplicates of an earlier episode) get ``NaN`` TQ, SACo and
score (``null`` in JSON) and a ``status`` of ``"short"`` or ``"duplicate"``; ``success`` is
reported for every episode because it is a property of its last state alone (line 8).
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from autorl._fs import atomic_write_text, canonical_json, sha256_json
from autorl.data import DatasetMetadata, OfflineDataset, load_dataset, save_dataset
from autorl.distill._clusters import assign_state_action_clusters, fit_state_action_clusters
from autorl.distill._config import DistillConfig
from autorl.distill._metrics import (
    combined_score,
    episode_success,
    find_duplicates,
    hash_episodes,
    minmax_normalize,
    trajectory_quality,
)
from autorl.distill._select import rank_episodes, retained_count
from autorl.errors import DatasetError, DistillError

__all__ = ["RESULT_SCHEMA", "DistillResult", "distill_cache_key", "distill_dataset"]

RESULT_SCHEMA = 1
"""Version of the algorithm's output and of :meth:`DistillResult.to_dict`; part of the cache key."""

STATUS_UNIQUE, STATUS_DUPLICATE, STATUS_SHORT = "unique", "duplicate", "short"

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def distill_cache_key(source_fingerprint: str, config: DistillConfig) -> str:
    """sha256 of the input fingerprint, every config field and the schema (DESIGN.md §3)."""
    return sha256_json(
        {"kind": "autorl.distill", "schema": RESULT_SCHEMA, "source": source_fingerprint, "config": config.to_dict()}
    )


@dataclass(frozen=True, kw_only=True, eq=False)
class DistillResult:
    """What Algorithm 1 returns, with the per-episode evidence behind the selection.

    Per-episode arrays have one entry per input episode, in the input file's order.
    """

    config: DistillConfig
    """The parameters used."""
    cache_key: str
    """Key of this result: sha256 over the source fingerprint and ``config`` (the distilled-subset key)."""
    source_fingerprint: str
    """Fingerprint of the input dataset."""
    subset_fingerprint: str
    """Fingerprint of :attr:`dataset`."""
    n_input: int
    """Episodes in the input."""
    n_short: int
    """Episodes dropped for being shorter than ``config.min_length``."""
    n_duplicate: int
    """Episodes dropped as duplicates of an earlier episode (line 1)."""
    n_unique: int
    """|D_unique|: episodes that were scored."""
    n_selected: int
    """n = ⌊α·|D_unique|⌋ (line 15)."""
    selected_episode_indices: IntArray
    """Input episode indices kept, ascending; episode j of :attr:`dataset` is input episode ``[j]``."""
    ranking: IntArray
    """Input indices of the unique episodes from best to worst (lines 13–16); ``ranking[:n_selected]`` is I_final."""
    tq: FloatArray
    """TQ_i (line 5); NaN for short and duplicate episodes."""
    saco: FloatArray
    """SACo_i = |V_i|/k (line 7); NaN for short and duplicate episodes."""
    success: BoolArray
    """success_i (line 8), for every episode."""
    score: FloatArray
    """Score_i (line 12); NaN for short and duplicate episodes."""
    status: tuple[str, ...]
    """``"unique"``, ``"duplicate"`` or ``"short"`` per episode."""
    duplicate_of: IntArray
    """For a duplicate, the input index of the kept copy; -1 otherwise."""
    dataset: OfflineDataset
    """D′: the selected episodes, byte-identical to their source, in input order."""
    from_cache: bool = False
    """Whether this result was loaded from the cache instead of computed."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (everything but the dataset arrays); NaN becomes ``None``."""

        def floats(a: FloatArray) -> list[float | None]:
            return [None if np.isnan(x) else float(x) for x in a.tolist()]

        return {
            "schema": RESULT_SCHEMA,
            "cache_key": self.cache_key,
            "source_fingerprint": self.source_fingerprint,
            "subset_fingerprint": self.subset_fingerprint,
            "config": self.config.to_dict(),
            "n_input": self.n_input,
            "n_short": self.n_short,
            "n_duplicate": self.n_duplicate,
            "n_unique": self.n_unique,
            "n_selected": self.n_selected,
            "n_selected_transitions": self.dataset.n_transitions,
            "selected_episode_indices": [int(i) for i in self.selected_episode_indices],
            "ranking": [int(i) for i in self.ranking],
            "tq": floats(self.tq),
            "saco": floats(self.saco),
            "success": [bool(x) for x in self.success],
            "score": floats(self.score),
            "status": list(self.status),
            "duplicate_of": [None if i < 0 else int(i) for i in self.duplicate_of.tolist()],
            "from_cache": self.from_cache,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, dataset: OfflineDataset, from_cache: bool = False) -> DistillResult:
        """Inverse of :meth:`to_dict`, given the subset dataset."""

        def floats(xs: list[float | None]) -> FloatArray:
            return np.asarray([np.nan if x is None else float(x) for x in xs], dtype=np.float64)

        if data.get("schema") != RESULT_SCHEMA:
            raise DistillError(f"DistillResult.schema: must be {RESULT_SCHEMA}, got {data.get('schema')!r}")
        return cls(
            config=DistillConfig.from_dict(data["config"]),
            cache_key=str(data["cache_key"]),
            source_fingerprint=str(data["source_fingerprint"]),
            subset_fingerprint=str(data["subset_fingerprint"]),
            n_input=int(data["n_input"]),
            n_short=int(data["n_short"]),
            n_duplicate=int(data["n_duplicate"]),
            n_unique=int(data["n_unique"]),
            n_selected=int(data["n_selected"]),
            selected_episode_indices=np.asarray(data["selected_episode_indices"], dtype=np.int64),
            ranking=np.asarray(data["ranking"], dtype=np.int64),
            tq=floats(data["tq"]),
            saco=floats(data["saco"]),
            success=np.asarray(data["success"], dtype=np.bool_),
            score=floats(data["score"]),
            status=tuple(str(s) for s in data["status"]),
            duplicate_of=np.asarray([-1 if i is None else int(i) for i in data["duplicate_of"]], dtype=np.int64),
            dataset=dataset,
            from_cache=from_cache,
        )


def distill_dataset(
    dataset: OfflineDataset,
    config: DistillConfig,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> DistillResult:
    """Select the top-α episodes of ``dataset`` by Algorithm 1.

    Steps: drop episodes shorter than ``config.min_length`` (Section 4.2); deduplicate by MD5
    of observations + actions (line 1); fit MiniBatchKMeans on (s_t, a_t), t ≥ 1, in chunks
    (lines 2–3); per episode TQ, SACo and success (lines 4–9); min-max normalise and score
    (lines 10–12); rank successes first, then the rest, and keep ⌊α·|D_unique|⌋ (lines 13–17).

    Args:
        dataset: the input D.
        config: the parameters (validated on construction).
        cache_dir: when given, results are stored under ``cache_dir/<cache_key>/`` (the subset
            as ``subset.h5`` and the rest as ``result.json``, each written atomically) and an
            identical later call loads them instead of recomputing.
        progress: show tqdm progress bars (on stderr) for the clustering passes.

    Raises:
        DistillError: no episode is long enough, ``k`` exceeds the number of pairs, or α keeps
            no episode; each message names the parameter.
        DatasetError: the input dataset is inconsistent (see ``OfflineDataset.validate``).

    Example:
        >>> from autorl.data import make_synthetic_dataset
        >>> ds = make_synthetic_dataset(n_episodes=8, seed=0)
        >>> result = distill_dataset(ds, DistillConfig(alpha=0.5, k=8), progress=False)
        >>> result.n_selected, result.dataset.n_episodes
        (4, 4)
    """
    source_fp = dataset.fingerprint()
    key = distill_cache_key(source_fp, config)
    entry = Path(cache_dir) / key if cache_dir is not None else None
    if entry is not None:
        cached = _load_cached(entry, key)
        if cached is not None:
            return cached
    result = _compute(dataset, config, source_fp=source_fp, key=key, progress=progress)
    if entry is not None:
        _store(entry, result)
    return result


def _compute(
    dataset: OfflineDataset, config: DistillConfig, *, source_fp: str, key: str, progress: bool
) -> DistillResult:
    dataset.validate(source="distill input")  # e.g. trailing transitions that end no episode
    starts, ends = dataset.episode_starts, dataset.episode_ends
    n_input = int(starts.size)
    lengths = ends - starts

    # Section 4.2: drop short episodes, then deduplicate what is left (line 1).
    short = lengths < config.min_length
    long_idx = np.flatnonzero(~short)
    if long_idx.size == 0:
        raise DistillError(
            f"DistillConfig.min_length: must be ≤ {int(lengths.max(initial=0))} (the longest episode's steps; "
            f"no episode is that long), got {config.min_length}"
        )
    digests = hash_episodes(dataset.observations, dataset.actions, starts[long_idx], ends[long_idx])
    dup_local = find_duplicates(digests)
    duplicate_of = np.full(n_input, -1, dtype=np.int64)
    is_dup = dup_local >= 0
    duplicate_of[long_idx[is_dup]] = long_idx[dup_local[is_dup]]
    unique_idx = long_idx[~is_dup]  # ascending input order
    unique_digests = np.asarray([d for d, dup in zip(digests, is_dup.tolist(), strict=True) if not dup])
    n_unique = int(unique_idx.size)

    # Line 2: check k against |SA_global| before clustering (and before α, so a bad k is named first).
    n_pairs = int(np.maximum(lengths[unique_idx] - 1, 0).sum())
    if config.k > n_pairs:
        raise DistillError(
            f"DistillConfig.k: must be ≤ {n_pairs} (the state-action pairs with t ≥ 1 of the {n_unique} unique "
            f"episodes), got {config.k}"
        )
    n_keep = retained_count(config.alpha, n_unique)
    if n_keep == 0:
        raise DistillError(
            f"DistillConfig.alpha: must be ≥ {1.0 / n_unique:.6g} (it keeps ⌊α·{n_unique}⌋ = 0 of {n_unique} "
            f"unique episodes), got {config.alpha}"
        )

    # Lines 3, 6–7: cluster in content-hash order so the fit does not depend on file order.
    canon = np.argsort(unique_digests, kind="stable")
    ep = unique_idx[canon]
    kmeans = fit_state_action_clusters(
        dataset.observations,
        dataset.actions,
        starts[ep],
        ends[ep],
        k=config.k,
        seed=config.seed,
        chunk_size=config.chunk_size,
        n_passes=config.n_passes,
        progress=progress,
    )
    visited = assign_state_action_clusters(
        kmeans,
        dataset.observations,
        dataset.actions,
        starts[ep],
        ends[ep],
        chunk_size=config.chunk_size,
        progress=progress,
    )
    saco_u = np.empty(n_unique, dtype=np.float64)
    saco_u[canon] = visited.astype(np.float64) / float(config.k)

    # Lines 5 and 8.
    # all episodes tile the file in order, so TQ needs no gather; dropped ones are masked below
    tq_u = trajectory_quality(dataset.rewards, starts, ends, gamma=config.gamma)[unique_idx]
    layout = dataset.metadata.layout
    if "achieved_goal" in layout and "desired_goal" in layout:
        ag, dg = layout["achieved_goal"], layout["desired_goal"]
        success = episode_success(
            dataset.final_observations,
            achieved_goal=(int(ag[0]), int(ag[1])),
            desired_goal=(int(dg[0]), int(dg[1])),
            tau=config.tau,
        )
    else:  # no goals (e.g. Hopper): the success term of line 8 is off; TQ and SACo rank alone
        success = np.zeros(n_input, dtype=np.bool_)

    # Lines 10–12.
    score_u = combined_score(
        minmax_normalize(tq_u),
        minmax_normalize(saco_u),
        success[unique_idx],
        w_tq=config.w_tq,
        w_saco=config.w_saco,
    )

    # Lines 13–16.
    order = rank_episodes(score_u, success[unique_idx], tie_break=unique_digests)
    ranking = unique_idx[order]
    selected = np.sort(ranking[:n_keep])

    tq = np.full(n_input, np.nan)
    saco = np.full(n_input, np.nan)
    score = np.full(n_input, np.nan)
    tq[unique_idx], saco[unique_idx], score[unique_idx] = tq_u, saco_u, score_u
    status = np.full(n_input, STATUS_UNIQUE, dtype=object)
    status[duplicate_of >= 0] = STATUS_DUPLICATE
    status[short] = STATUS_SHORT

    # Line 17: D′ keeps whole episodes, so boundaries, terminal and timeout flags are untouched.
    extra = dict(dataset.metadata.extra)
    extra["distill"] = {
        "algorithm": "PLASDecoupledCVAE Algorithm 1",
        "cache_key": key,
        "source_fingerprint": source_fp,
        "config": config.to_dict(),
        "n_input": n_input,
        "n_unique": n_unique,
        "n_selected": n_keep,
        "success_term": "achieved_goal" in layout and "desired_goal" in layout,
    }
    meta = DatasetMetadata.from_dict({**dataset.metadata.to_dict(), "extra": extra})
    subset = dataset.select_episodes(selected, metadata=meta)

    return DistillResult(
        config=config,
        cache_key=key,
        source_fingerprint=source_fp,
        subset_fingerprint=subset.fingerprint(),
        n_input=n_input,
        n_short=int(short.sum()),
        n_duplicate=int(is_dup.sum()),
        n_unique=n_unique,
        n_selected=n_keep,
        selected_episode_indices=selected.astype(np.int64),
        ranking=ranking.astype(np.int64),
        tq=tq,
        saco=saco,
        success=success,
        score=score,
        status=tuple(str(s) for s in status),
        duplicate_of=duplicate_of,
        dataset=subset,
    )


# -- cache -----------------------------------------------------------------------------------
_SUBSET, _RESULT = "subset.h5", "result.json"


def _store(entry: Path, result: DistillResult) -> None:
    """Subset first, then the JSON: a reader that finds ``result.json`` finds a complete entry."""
    entry.mkdir(parents=True, exist_ok=True)
    save_dataset(result.dataset, entry / _SUBSET)
    atomic_write_text(entry / _RESULT, canonical_json(result.to_dict() | {"from_cache": False}))


def _load_cached(entry: Path, key: str) -> DistillResult | None:
    """The cached result under ``entry``, or None on a miss; a damaged entry is a miss (with a warning)."""
    result_path = entry / _RESULT
    if not result_path.is_file():
        return None
    try:
        data = json.loads(result_path.read_text(encoding="utf-8"))
        subset = load_dataset(entry / _SUBSET)
        result = DistillResult.from_dict(data, dataset=subset, from_cache=True)
        if result.cache_key != key or result.subset_fingerprint != subset.fingerprint():
            raise DistillError("key or subset fingerprint does not match")
    except (OSError, ValueError, KeyError, TypeError, DatasetError, DistillError) as exc:
        warnings.warn(f"ignoring damaged distill cache entry {entry}: {exc}; recomputing", stacklevel=3)
        return None
    return result
