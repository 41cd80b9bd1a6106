"""The distillation configuration: every parameter of Algorithm 1, validated on construction.

A :class:`DistillConfig` together with the input dataset's fingerprint determines the
distilled subset exactly (DESIGN.md §3), so every field here is part of the cache key.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from autorl._validate import from_dict, number, store_floats

__all__ = ["CONFIG_SCHEMA", "DistillConfig"]

CONFIG_SCHEMA = 1
"""Version of :meth:`DistillConfig.to_dict`'s layout."""

_MAX_SEED = 2**32 - 1  # scikit-learn's random_state must fit an unsigned 32-bit int


@dataclass(frozen=True, kw_only=True)
class DistillConfig:
    """Parameters of Algorithm 1 plus the knobs of its scalable implementation.

    Example:
        >>> DistillConfig(alpha=0.5, k=2000).w_tq
        1.0
        >>> DistillConfig(alpha=0.0)
        Traceback (most recent call last):
        ...
        autorl.errors.ConfigError: DistillConfig.alpha: must be in (0, 1], got 0.0
    """

    alpha: float = 0.5
    """Retention rate α: keep ⌊α·|D_unique|⌋ episodes (Algorithm 1, line 15); 0 < α ≤ 1."""
    k: int = 2000
    """Number of MiniBatchKMeans clusters (line 3); ≥ 1 and at most the number of (s_t, a_t), t ≥ 1."""
    w_tq: float = 1.0
    """Weight of the normalised trajectory quality in the score (line 12); ≥ 0."""
    w_saco: float = 1.0
    """Weight of the normalised state–action coverage in the score (line 12); ≥ 0."""
    tau: float = 0.05
    """Success threshold τ on ‖achieved_goal − desired_goal‖₂ at the last state (line 8); > 0."""
    min_length: int = 2
    """Episodes with fewer transitions are dropped before deduplication (Section 4.2); ≥ 1.

    The default 2 guarantees every kept episode has at least one pair with t ≥ 1 (line 2)."""
    gamma: float = 1.0
    """Discount of TQ (Equation 1); the paper uses 1.0 (undiscounted, line 5); 0 < γ ≤ 1."""
    seed: int = 0
    """Seed of MiniBatchKMeans (centroid initialisation and reassignment); 0 ≤ seed < 2³²."""
    chunk_size: int = 65_536
    """State–action pairs per ``partial_fit`` / ``predict`` call; bounds memory; ≥ 1.

    Chunks hold whole episodes, so a chunk may exceed this by one episode; the first chunk is
    grown to at least ``k`` pairs because MiniBatchKMeans initialises its centroids from it."""
    n_passes: int = 1
    """Passes of ``partial_fit`` over all state–action pairs before assignment; ≥ 1."""

    def __post_init__(self) -> None:
        c = "DistillConfig"
        number(c, "alpha", self.alpha, gt=0, le=1)
        number(c, "k", self.k, integer=True, ge=1)
        number(c, "w_tq", self.w_tq, ge=0)
        number(c, "w_saco", self.w_saco, ge=0)
        number(c, "tau", self.tau, gt=0)
        number(c, "min_length", self.min_length, integer=True, ge=1)
        number(c, "gamma", self.gamma, gt=0, le=1)
        number(c, "seed", self.seed, integer=True, ge=0, le=_MAX_SEED)
        number(c, "chunk_size", self.chunk_size, integer=True, ge=1)
        number(c, "n_passes", self.n_passes, integer=True, ge=1)
        # store floats as floats so that 1 and 1.0 give the same cache key
        store_floats(self, ("alpha", "w_tq", "w_saco", "tau", "gamma"))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict with a schema version (the cache key hashes it)."""
        return {"schema": CONFIG_SCHEMA, **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DistillConfig:
        """Inverse of :meth:`to_dict`; unknown keys are rejected naming the key."""
        return from_dict(cls, data, schema=CONFIG_SCHEMA)
