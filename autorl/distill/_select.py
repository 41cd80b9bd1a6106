"""Episode ranking and the retention rule of Algorithm 1 (lines 13–16).

Ties are broken by a caller-supplied key that does not depend on file order (the orchestrator
passes each episode's MD5 digest), so the selection is a function of the episodes' contents.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import numpy.typing as npt

from autorl.errors import DistillError

__all__ = ["rank_episodes", "retained_count"]


def retained_count(alpha: float, n_unique: int) -> int:
    """n = ⌊α·|D_unique|⌋ (Algorithm 1, line 15).

    α is read as the decimal it prints as, so ``0.29 × 100`` keeps 29 episodes although the
    binary product is 28.999…; the result may be 0 for tiny α (the caller decides what that means).

    Example:
        >>> retained_count(0.5, 7), retained_count(0.29, 100), retained_count(1.0, 3)
        (3, 29, 3)
    """
    if not (math.isfinite(alpha) and 0.0 < alpha <= 1.0):
        raise DistillError(f"alpha={alpha!r}: must be in (0, 1]")
    if n_unique < 0:
        raise DistillError(f"n_unique={n_unique!r}: must be ≥ 0")
    return math.floor(Fraction(repr(float(alpha))) * n_unique)


def rank_episodes(
    score: npt.ArrayLike, success: npt.ArrayLike, *, tie_break: npt.ArrayLike | None = None
) -> npt.NDArray[np.int64]:
    """Positions of the episodes from best to worst (Algorithm 1, lines 13–14 and 16).

    Successful episodes come first, by descending score among themselves; then the others by
    descending score. Equal (success, score) pairs are ordered by ascending ``tie_break``
    (any sortable values, e.g. content hashes), then by position. ``I_final`` is the first
    ``n`` entries.

    Example:
        >>> rank_episodes([0.5, 1.5, 2.0, 0.5], [False, True, False, False]).tolist()
        [1, 2, 0, 3]
        >>> rank_episodes([0.5, 0.5], [False, False], tie_break=["b", "a"]).tolist()
        [1, 0]
    """
    sc = np.asarray(score, dtype=np.float64).reshape(-1)
    su = np.asarray(success, dtype=np.bool_).reshape(-1)
    if sc.shape != su.shape:
        raise DistillError(f"score has {sc.size} entries but success has {su.size}")
    if np.any(np.isnan(sc)):
        raise DistillError("cannot rank NaN scores")
    keys: list[npt.NDArray[np.generic]] = [np.arange(sc.size, dtype=np.int64)]
    if tie_break is not None:
        tb = np.asarray(tie_break)
        if tb.shape != sc.shape:
            raise DistillError(f"tie_break has {tb.size} entries but score has {sc.size}")
        keys.append(tb)
    # np.lexsort sorts by the last key first: success desc, then score desc, then tie-breaks.
    keys += [-sc, ~su]
    return np.lexsort(keys).astype(np.int64)
