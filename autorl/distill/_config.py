"""The distillation configuration: every parameter of Algorithm 1, validated on construction.

A :class:`DistillConfig` together with the input dataset's fingerprint determines the
distilled subset exactly (DESIGN.md §3), so every field here is part of the cache key.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from autorl.errors import DistillError

__all__ = ["CONFIG_SCHEMA", "DistillConfig"]

CONFIG_SCHEMA = 1
"""Version of :meth:`DistillConfig.to_dict`'s layout."""

_MAX_SEED = 2**32 - 1  # scikit-learn's random_state must fit an unsigned 32-bit int


def _require(ok: bool, field: str, value: object, rule: str) -> None:
    if not ok:
        raise DistillError(f"{field}={value!r}: must be {rule}")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(float(value))


@dataclass(frozen=True, kw_only=True)
class DistillConfig:
    """Parameters of Algorithm 1 plus the knobs of its scalable implementation.

    Example:
        >>> DistillConfig(alpha=0.5, k=2000).w_tq
        1.0
        >>> DistillConfig(alpha=0.0)
        Traceback (most recent call last):
        ...
        autorl.errors.DistillError: alpha=0.0: must be in (0, 1]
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
        _require(_is_real(self.alpha) and 0.0 < float(self.alpha) <= 1.0, "alpha", self.alpha, "in (0, 1]")
        _require(_is_int(self.k) and self.k >= 1, "k", self.k, "an integer ≥ 1")
        _require(_is_real(self.w_tq) and float(self.w_tq) >= 0.0, "w_tq", self.w_tq, "a finite number ≥ 0")
        _require(_is_real(self.w_saco) and float(self.w_saco) >= 0.0, "w_saco", self.w_saco, "a finite number ≥ 0")
        _require(_is_real(self.tau) and float(self.tau) > 0.0, "tau", self.tau, "a finite number > 0")
        _require(_is_int(self.min_length) and self.min_length >= 1, "min_length", self.min_length, "an integer ≥ 1")
        _require(_is_real(self.gamma) and 0.0 < float(self.gamma) <= 1.0, "gamma", self.gamma, "in (0, 1]")
        _require(
            _is_int(self.seed) and 0 <= self.seed <= _MAX_SEED, "seed", self.seed, f"an integer in [0, {_MAX_SEED}]"
        )
        _require(_is_int(self.chunk_size) and self.chunk_size >= 1, "chunk_size", self.chunk_size, "an integer ≥ 1")
        _require(_is_int(self.n_passes) and self.n_passes >= 1, "n_passes", self.n_passes, "an integer ≥ 1")
        # store floats as floats so that 1 and 1.0 give the same cache key
        for name in ("alpha", "w_tq", "w_saco", "tau", "gamma"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict with a schema version (the cache key hashes it)."""
        return {"schema": CONFIG_SCHEMA, **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DistillConfig:
        """Inverse of :meth:`to_dict`; unknown keys are rejected naming the key."""
        values = dict(data)
        schema = values.pop("schema", CONFIG_SCHEMA)
        if schema != CONFIG_SCHEMA:
            raise DistillError(f"schema={schema!r}: unsupported DistillConfig schema (expected {CONFIG_SCHEMA})")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(values) - known)
        if unknown:
            raise DistillError(f"{unknown[0]}: unknown DistillConfig field (known: {', '.join(sorted(known))})")
        return cls(**values)
