"""The held-out split of off-policy evaluation: seeded, disjoint, complete, refused when a side is empty."""

from __future__ import annotations

import numpy as np
import pytest

from autorl.data import HoldoutSplit, OfflineDataset, check_split, split_episodes
from autorl.errors import ConfigError, DatasetError


def test_split_is_seeded_disjoint_and_complete(reach_dataset: OfflineDataset) -> None:
    train, held = split_episodes(reach_dataset, HoldoutSplit(fraction=0.25, seed=3))
    assert (train.n_episodes, held.n_episodes) == (6, 2)
    assert train.n_transitions + held.n_transitions == reach_dataset.n_transitions
    rows = {tuple(r) for r in np.round(reach_dataset.observations, 6)}
    assert {tuple(r) for r in np.round(train.observations, 6)} | {
        tuple(r) for r in np.round(held.observations, 6)
    } == rows
    again = split_episodes(reach_dataset, HoldoutSplit(fraction=0.25, seed=3))[1]
    np.testing.assert_array_equal(again.observations, held.observations)
    other = split_episodes(reach_dataset, HoldoutSplit(fraction=0.25, seed=4))[1]
    assert train.metadata.extra["split"] == "train" and held.metadata.extra["holdout"]["n_heldout"] == 2
    assert train.fingerprint() != reach_dataset.fingerprint()
    assert other.n_episodes == 2


@pytest.mark.parametrize(("fraction", "words"), [(0.01, "no held-out episodes"), (0.99, "no training episodes")])
def test_an_empty_side_is_refused_with_the_fix(fraction: float, words: str) -> None:
    with pytest.raises(DatasetError, match=f"leaves {words}; set it to at least 0.125 and at most 0.875"):
        check_split(8, HoldoutSplit(fraction=fraction))


def test_fraction_must_be_inside_the_unit_interval() -> None:
    with pytest.raises(ConfigError, match="fraction"):
        HoldoutSplit(fraction=1.0)
