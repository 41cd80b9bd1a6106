"""The held-out split of off-policy evaluation: episodes that no policy ever trains on.

:func:`split_episodes` permutes the episode indices with ``SeedSequence([seed, HOLDOUT_TAG])``
and holds out the *last* ``round(fraction · n)`` of that order; the rest, in file order, is the
training data (distillation, CVAE and policy all see only it). A split that leaves either side
empty is refused with the counts and the fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from autorl._validate import number
from autorl.data._dataset import OfflineDataset
from autorl.errors import DatasetError

__all__ = ["HOLDOUT_TAG", "HoldoutSplit", "check_split", "split_episodes"]

HOLDOUT_TAG = 0x0FE5
"""Mixed into the split's seed, so the split differs from every other use of the same seed."""


@dataclass(frozen=True, kw_only=True)
class HoldoutSplit:
    """``fraction`` of the episodes, chosen by ``seed``, kept for off-policy evaluation."""

    fraction: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        number("HoldoutSplit", "fraction", self.fraction, gt=0, lt=1)
        number("HoldoutSplit", "seed", self.seed, integer=True, ge=0)

    def to_dict(self) -> dict[str, Any]:
        return {"fraction": self.fraction, "seed": self.seed}

    def counts(self, n_episodes: int) -> tuple[int, int]:
        """(training, held-out) episode counts for a dataset of ``n_episodes``."""
        held = math.floor(self.fraction * n_episodes + 0.5)
        return n_episodes - held, held


def check_split(n_episodes: int, split: HoldoutSplit, *, source: str = "dataset") -> tuple[int, int]:
    """(training, held-out) counts of ``split`` on ``n_episodes``; refuses an empty side (one line, with the fix)."""
    n = n_episodes
    train_n, held_n = split.counts(n)
    if held_n == 0 or train_n == 0:
        side = "no held-out episodes" if held_n == 0 else "no training episodes"
        fix = f"to at least {1 / n:.3g} and at most {1 - 1 / n:.3g}" if n > 1 else "on a dataset of 2 or more episodes"
        raise DatasetError(f"{source}: objective.holdout {split.fraction} of {n} episodes leaves {side}; set it {fix}")
    return train_n, held_n


def split_episodes(
    dataset: OfflineDataset, split: HoldoutSplit, *, source: str = "dataset"
) -> tuple[OfflineDataset, OfflineDataset]:
    """(training episodes, held-out episodes), each in file order.

    Raises:
        DatasetError: either side would hold no episode.
    """
    n = dataset.n_episodes
    train_n, held_n = check_split(n, split, source=source)
    order = np.random.default_rng(np.random.SeedSequence([split.seed, HOLDOUT_TAG])).permutation(n)
    held = np.sort(order[train_n:])
    train = np.sort(order[:train_n])
    extra = {"holdout": {**split.to_dict(), "n_train": train_n, "n_heldout": held_n}}
    meta = dataset.metadata
    meta_t = replace(meta, extra={**meta.extra, **extra, "split": "train"})
    meta_h = replace(meta, extra={**meta.extra, **extra, "split": "heldout"})
    return dataset.select_episodes(train, metadata=meta_t), dataset.select_episodes(held, metadata=meta_h)
