"""Stage 2 of the pipeline: dataset distillation (Algorithm 1) and the K sensitivity (Appendix C).

:func:`distill_dataset` turns a dataset D into the top-α subset D′ by trajectory quality (TQ),
state–action coverage (SACo) and success, cached by the input fingerprint and every parameter.
:func:`sweep_k` compares cluster counts K by the k-NN spread and PCA-2D bin density of their
subsets. The metric functions are pure numpy/scikit-learn and usable on their own.

Example:
    >>> from autorl.data import make_synthetic_dataset
    >>> from autorl.distill import DistillConfig, distill_dataset
    >>> ds = make_synthetic_dataset(n_episodes=8, seed=0)
    >>> distill_dataset(ds, DistillConfig(alpha=0.5, k=8), progress=False).n_selected
    4
"""

from __future__ import annotations

from autorl.distill._clusters import assign_state_action_clusters, fit_state_action_clusters, pair_rows
from autorl.distill._config import DistillConfig
from autorl.distill._distill import DistillResult, distill_cache_key, distill_dataset
from autorl.distill._k_sensitivity import (
    DEFAULT_KS,
    KSweepConfig,
    KSweepPoint,
    KSweepResult,
    bin_density,
    knn_spread,
    pareto_optimal,
    pca_2d,
    standardize,
    sweep_k,
)
from autorl.distill._metrics import (
    combined_score,
    episode_success,
    find_duplicates,
    hash_episodes,
    minmax_normalize,
    state_action_coverage,
    trajectory_quality,
)
from autorl.distill._select import rank_episodes, retained_count

__all__ = [
    "DEFAULT_KS",
    "DistillConfig",
    "DistillResult",
    "KSweepConfig",
    "KSweepPoint",
    "KSweepResult",
    "assign_state_action_clusters",
    "bin_density",
    "combined_score",
    "distill_cache_key",
    "distill_dataset",
    "episode_success",
    "find_duplicates",
    "fit_state_action_clusters",
    "hash_episodes",
    "knn_spread",
    "minmax_normalize",
    "pair_rows",
    "pareto_optimal",
    "pca_2d",
    "rank_episodes",
    "retained_count",
    "standardize",
    "state_action_coverage",
    "sweep_k",
    "trajectory_quality",
]
