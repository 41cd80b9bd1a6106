"""Sensitivity of the distilled subset to the cluster count K (Appendix C).

For each K the top-α subset is selected by Algorithm 1 and its state–action pairs X are scored
by two metrics: the k-NN spread (Eq. 10, coverage) and the average PCA-2D bin density (Eq. 11,
robustness). K values on the Pareto front of (spread, density), both maximised, are marked.

X is a seeded uniform subsample of at most ``max_points`` of the subset's (s_t, a_t) pairs
(all t), standardised to zero mean and unit variance (a constant column becomes 0). Both
metrics are computed on the same X. Subsampling keeps the k-NN search affordable at millions
of pairs, but the k-NN distance grows as points thin out and the bin counts scale with |X|:
compare spreads and densities only between runs with the same ``max_points``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt
from sklearn.neighbors import NearestNeighbors

from autorl._validate import from_dict, number, positive_ints
from autorl.data import OfflineDataset
from autorl.distill._config import DistillConfig
from autorl.distill._distill import distill_dataset
from autorl.errors import ConfigError, DistillError

__all__ = [
    "DEFAULT_KS",
    "KSweepConfig",
    "KSweepPoint",
    "KSweepResult",
    "bin_density",
    "knn_spread",
    "pareto_optimal",
    "pca_2d",
    "standardize",
    "subset_state_actions",
    "sweep_k",
]

DEFAULT_KS = (500, 1000, 2000, 4000, 5000)
"""The K values of Appendix C."""

SWEEP_SCHEMA = 1

FloatArray = npt.NDArray[np.float64]


def standardize(x: npt.ArrayLike) -> FloatArray:
    """Columns to zero mean and unit variance (population std); a constant column becomes 0.

    Example:
        >>> standardize([[1.0, 5.0], [3.0, 5.0]]).tolist()
        [[-1.0, 0.0], [1.0, 0.0]]
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2:
        raise DistillError(f"expected a 2-D array of points, got shape {a.shape}")
    if a.shape[0] == 0:
        return a.copy()
    mean = a.mean(axis=0)
    std = a.std(axis=0)
    std[std == 0.0] = 1.0
    return np.asarray((a - mean) / std, dtype=np.float64)


def knn_spread(points: npt.ArrayLike, *, n_neighbors: int = 50) -> float:
    """Mean Euclidean distance to the ``n_neighbors``-th nearest other point (Eq. 10).

    A point is not its own neighbour; coincident points count at distance 0.

    Example:
        >>> knn_spread([[0.0], [1.0], [3.0]], n_neighbors=1)
        1.3333333333333333
    """
    x = np.asarray(points, dtype=np.float64)
    if n_neighbors < 1:
        raise DistillError(f"n_neighbors={n_neighbors!r}: must be an integer ≥ 1")
    if x.ndim != 2 or x.shape[0] <= n_neighbors:
        raise DistillError(f"n_neighbors={n_neighbors}: needs more than {n_neighbors} points, got {x.shape[0]}")
    nn = NearestNeighbors(n_neighbors=n_neighbors).fit(x)
    dist, _ = nn.kneighbors()  # X=None: each point's neighbours exclude itself
    return float(np.mean(dist[:, -1]))


def pca_2d(points: npt.ArrayLike) -> FloatArray:
    """Project centred points onto their two leading principal axes.

    Computed from the d×d covariance (memory O(d²) beyond the input); each axis's sign is fixed
    so that its largest-magnitude loading is positive, making the projection deterministic.
    With fewer than two dimensions the missing axis is all zeros.
    """
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise DistillError(f"expected a non-empty 2-D array of points, got shape {x.shape}")
    centred = x - x.mean(axis=0)
    cov = centred.T @ centred / max(x.shape[0] - 1, 1)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    axes = vecs[:, ::-1][:, : min(2, x.shape[1])]
    signs = np.sign(axes[np.argmax(np.abs(axes), axis=0), np.arange(axes.shape[1])])
    signs[signs == 0] = 1.0
    proj = centred @ (axes * signs)
    if proj.shape[1] < 2:
        proj = np.concatenate([proj, np.zeros((proj.shape[0], 2 - proj.shape[1]))], axis=1)
    return np.asarray(proj, dtype=np.float64)


def bin_density(points_2d: npt.ArrayLike, *, grid_size: int = 50) -> float:
    """Average count over occupied bins of a ``grid_size``×``grid_size`` grid (Eq. 11).

    The grid spans the points' bounding box; equal to |X| / |B_active|.

    Example:
        >>> bin_density([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]], grid_size=2)
        1.5
    """
    p = np.asarray(points_2d, dtype=np.float64)
    if grid_size < 1:
        raise DistillError(f"grid_size={grid_size!r}: must be an integer ≥ 1")
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] == 0:
        raise DistillError(f"expected a non-empty (N, 2) array of projected points, got shape {p.shape}")
    counts, _, _ = np.histogram2d(p[:, 0], p[:, 1], bins=grid_size)
    active = counts[counts > 0]
    return float(active.mean())


def pareto_optimal(spread: npt.ArrayLike, density: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Which points no other point dominates (≥ in both, > in one), both maximised.

    Example:
        >>> pareto_optimal([1.0, 2.0, 3.0, 2.0], [3.0, 2.0, 1.0, 1.0]).tolist()
        [True, True, True, False]
    """
    s = np.asarray(spread, dtype=np.float64).reshape(-1)
    d = np.asarray(density, dtype=np.float64).reshape(-1)
    if s.shape != d.shape:
        raise DistillError(f"spread has {s.size} entries but density has {d.size}")
    ge = (s[None, :] >= s[:, None]) & (d[None, :] >= d[:, None])
    gt = (s[None, :] > s[:, None]) | (d[None, :] > d[:, None])
    dominated = np.any(ge & gt, axis=1)
    return np.asarray(~dominated, dtype=np.bool_)


def subset_state_actions(
    dataset: OfflineDataset, *, max_points: int, rng: np.random.Generator
) -> npt.NDArray[np.float32]:
    """concat(s_t, a_t) of all transitions of ``dataset``, uniformly subsampled to ``max_points`` rows."""
    n = dataset.n_transitions
    rows = np.arange(n) if n <= max_points else np.sort(rng.choice(n, size=max_points, replace=False))
    return np.concatenate([dataset.observations[rows], dataset.actions[rows]], axis=1).astype(np.float32)


@dataclass(frozen=True, kw_only=True)
class KSweepConfig:
    """Parameters of the K-sensitivity analysis (Appendix C)."""

    ks: tuple[int, ...] = DEFAULT_KS
    """Cluster counts to compare; distinct integers ≥ 1."""
    distill: DistillConfig = field(default_factory=lambda: DistillConfig(alpha=0.5))
    """Algorithm 1 parameters for every K (its ``k`` is replaced by each K); the paper keeps the top 50%."""
    n_neighbors: int = 50
    """k_nn of the spread metric (Eq. 10); the paper uses 50."""
    grid_size: int = 50
    """Bins per axis of the PCA-2D grid (Eq. 11)."""
    max_points: int = 20_000
    """At most this many state–action pairs per subset enter both metrics (seeded subsample)."""
    seed: int = 0
    """Seed of the subsample (the same for every K)."""

    def __post_init__(self) -> None:
        c = "KSweepConfig"
        ks = positive_ints(c, "ks", tuple(self.ks) if isinstance(self.ks, (list, tuple)) else self.ks)
        if len(set(ks)) != len(ks):
            raise ConfigError(c, "ks", "values must be distinct", list(ks))
        object.__setattr__(self, "ks", ks)
        if not isinstance(self.distill, DistillConfig):
            raise ConfigError(c, "distill", "must be a DistillConfig", self.distill)
        number(c, "n_neighbors", self.n_neighbors, integer=True, ge=1)
        number(c, "grid_size", self.grid_size, integer=True, ge=1)
        number(c, "max_points", self.max_points, integer=True, gt=self.n_neighbors)
        number(c, "seed", self.seed, integer=True, ge=0)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SWEEP_SCHEMA,
            "ks": list(self.ks),
            "distill": self.distill.to_dict(),
            "n_neighbors": self.n_neighbors,
            "grid_size": self.grid_size,
            "max_points": self.max_points,
            "seed": self.seed,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> KSweepConfig:
        """Inverse of :meth:`to_dict`; unknown keys and other schemas are rejected naming the key."""
        body = dict(data)
        if "ks" in body:
            body["ks"] = tuple(int(k) for k in body["ks"])
        if isinstance(body.get("distill"), dict):
            body["distill"] = DistillConfig.from_dict(body["distill"])
        return from_dict(cls, body, schema=SWEEP_SCHEMA)


@dataclass(frozen=True, kw_only=True)
class KSweepPoint:
    """The metrics of one K."""

    k: int
    """Cluster count."""
    spread: float
    """k-NN spread of the subset (Eq. 10)."""
    density: float
    """Average PCA-2D bin density of the subset (Eq. 11)."""
    pareto: bool
    """Whether no other K has both a higher-or-equal spread and density (one strictly)."""
    n_selected: int
    """Episodes in the subset."""
    n_transitions: int
    """Transitions in the subset."""
    n_points: int
    """|X|: pairs that entered the metrics (≤ ``max_points``)."""
    cache_key: str
    """Distilled-subset key of this K's subset."""

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True, kw_only=True)
class KSweepResult:
    """Outcome of :func:`sweep_k`: one :class:`KSweepPoint` per K, in the order of ``config.ks``."""

    config: KSweepConfig
    source_fingerprint: str
    """Fingerprint of the input dataset."""
    task: str
    """Task of the input dataset (labels the figure)."""
    points: tuple[KSweepPoint, ...]

    @property
    def pareto_ks(self) -> tuple[int, ...]:
        """The Pareto-optimal K values, ascending."""
        return tuple(sorted(p.k for p in self.points if p.pareto))

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SWEEP_SCHEMA,
            "config": self.config.to_dict(),
            "source_fingerprint": self.source_fingerprint,
            "task": self.task,
            "points": [p.to_dict() for p in self.points],
            "pareto_ks": list(self.pareto_ks),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> KSweepResult:
        if data.get("schema") != SWEEP_SCHEMA:
            raise DistillError(f"schema={data.get('schema')!r}: unsupported KSweepResult schema")
        return cls(
            config=KSweepConfig.from_dict(data["config"]),
            source_fingerprint=str(data["source_fingerprint"]),
            task=str(data["task"]),
            points=tuple(KSweepPoint(**p) for p in data["points"]),
        )


def sweep_k(
    dataset: OfflineDataset,
    config: KSweepConfig,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> KSweepResult:
    """Run Algorithm 1 for each K and score the subsets (Appendix C, Figure 5).

    Args:
        dataset: the input D.
        config: the Ks, the Algorithm 1 parameters and the metric settings.
        cache_dir: passed to :func:`distill_dataset` (each K's subset is cached on its own key).
        progress: show progress bars.

    Raises:
        DistillError: a K exceeds the number of pairs, or a subset has too few pairs for the
            k-NN metric.

    Example:
        >>> from autorl.data import make_synthetic_dataset
        >>> ds = make_synthetic_dataset(n_episodes=16, seed=0)
        >>> cfg = KSweepConfig(ks=(4, 8), n_neighbors=5, grid_size=10)
        >>> [p.k for p in sweep_k(ds, cfg, progress=False).points]
        [4, 8]
    """
    # validate every K up front (DistillConfig names the field) before any clustering
    distill_configs = [replace(config.distill, k=k) for k in config.ks]
    spreads, densities, rows = [], [], []
    for k, dcfg in zip(config.ks, distill_configs, strict=True):
        result = distill_dataset(dataset, dcfg, cache_dir=cache_dir, progress=progress)
        x = standardize(subset_state_actions(result.dataset, max_points=config.max_points, rng=_rng(config.seed)))
        if x.shape[0] <= config.n_neighbors:
            raise DistillError(
                f"n_neighbors={config.n_neighbors}: the K={k} subset has only {x.shape[0]} state-action pairs"
            )
        spreads.append(knn_spread(x, n_neighbors=config.n_neighbors))
        densities.append(bin_density(pca_2d(x), grid_size=config.grid_size))
        rows.append((k, result.n_selected, result.dataset.n_transitions, int(x.shape[0]), result.cache_key))
    pareto = pareto_optimal(spreads, densities)
    points = tuple(
        KSweepPoint(
            k=k,
            spread=spreads[i],
            density=densities[i],
            pareto=bool(pareto[i]),
            n_selected=n_sel,
            n_transitions=n_tr,
            n_points=n_pts,
            cache_key=key,
        )
        for i, (k, n_sel, n_tr, n_pts, key) in enumerate(rows)
    )
    return KSweepResult(
        config=config, source_fingerprint=dataset.fingerprint(), task=dataset.metadata.task, points=points
    )


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)
