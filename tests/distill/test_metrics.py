"""TQ, SACo, success, hashing/dedupe, normalisation and score on hand-computed cases (Algorithm 1, lines 1–12)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autorl.distill import (
    combined_score,
    episode_success,
    find_duplicates,
    hash_episodes,
    minmax_normalize,
    state_action_coverage,
    trajectory_quality,
)
from autorl.errors import DistillError

# -- TQ (line 5) -----------------------------------------------------------------------------


def test_tq_is_the_undiscounted_return_per_episode() -> None:
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert trajectory_quality(rewards, [0, 2], [2, 5]).tolist() == [3.0, 12.0]


def test_tq_with_discount() -> None:
    # episode 2: 3 + 0.5·4 + 0.25·5 = 6.25
    assert trajectory_quality([1.0, 2.0, 3.0, 4.0, 5.0], [0, 2], [2, 5], gamma=0.5).tolist() == [2.0, 6.25]


def test_tq_of_a_subset_of_episodes_in_any_order() -> None:
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert trajectory_quality(rewards, [2, 0], [5, 2]).tolist() == [12.0, 3.0]
    assert trajectory_quality(rewards, [2, 0], [5, 2], gamma=0.5).tolist() == [6.25, 2.0]
    assert trajectory_quality(rewards, [1, 1], [1, 4]).tolist() == [0.0, 9.0]  # empty episode → 0


def test_tq_is_bit_equal_for_equal_episodes_anywhere_in_the_file() -> None:
    rng = np.random.default_rng(0)
    ep = rng.normal(size=37)
    rewards = np.concatenate([rng.normal(size=1001), ep, rng.normal(size=5), ep])
    a, b = trajectory_quality(rewards, [1001, 1043], [1038, 1080])
    assert a == b


def test_tq_rejects_bad_gamma_and_bounds() -> None:
    with pytest.raises(DistillError, match="gamma"):
        trajectory_quality([1.0], [0], [1], gamma=0.0)
    with pytest.raises(DistillError, match="exceed"):
        trajectory_quality([1.0], [0], [2])


# -- dedupe (line 1) -------------------------------------------------------------------------


def test_hash_is_md5_of_observations_then_actions() -> None:
    obs = np.arange(12, dtype=np.float32).reshape(6, 2)
    act = np.arange(6, dtype=np.float32).reshape(6, 1) * -1
    digests = hash_episodes(obs, act, [0, 2], [2, 6])
    expected = hashlib.md5(obs[2:6].tobytes() + act[2:6].tobytes()).hexdigest()
    assert digests[1] == expected
    assert digests[0] != digests[1]


def test_equal_content_hashes_equal_and_one_bit_differs() -> None:
    obs = np.zeros((6, 3), np.float32)
    act = np.ones((6, 2), np.float32)
    a, b, c = hash_episodes(obs, act, [0, 2, 4], [2, 4, 6])
    assert a == b == c
    act[5, 1] = np.nextafter(np.float32(1), np.float32(2))
    assert hash_episodes(obs, act, [0, 4], [2, 6])[0] != hash_episodes(obs, act, [0, 4], [2, 6])[1]


def test_find_duplicates_points_at_the_first_copy() -> None:
    assert find_duplicates(["x", "y", "x", "z", "y", "x"]).tolist() == [-1, -1, 0, -1, 1, 0]
    assert find_duplicates([]).tolist() == []


# -- SACo (lines 6–7) ------------------------------------------------------------------------


def test_saco_counts_distinct_clusters_over_k() -> None:
    labels = [3, 3, 3, 0, 1, 2, 1, 9]
    episode = [0, 0, 0, 1, 1, 1, 1, 3]
    # ep0 {3} → 1/10; ep1 {0, 1, 2} → 3/10; ep2 none → 0; ep3 {9} → 1/10
    assert state_action_coverage(labels, episode, 4, 10).tolist() == [0.1, 0.3, 0.0, 0.1]


def test_saco_rejects_labels_outside_k() -> None:
    with pytest.raises(DistillError, match=r"\[0, 2\)"):
        state_action_coverage([0, 2], [0, 0], 1, 2)


@settings(max_examples=60, deadline=None)
@given(
    k=st.integers(1, 20),
    data=st.data(),
)
def test_saco_is_in_unit_interval_and_matches_a_set_count(k: int, data: st.DataObject) -> None:
    n_ep = data.draw(st.integers(1, 6))
    pairs = data.draw(st.lists(st.tuples(st.integers(0, n_ep - 1), st.integers(0, k - 1)), max_size=60))
    ep = [p[0] for p in pairs]
    lab = [p[1] for p in pairs]
    saco = state_action_coverage(lab, ep, n_ep, k)
    assert np.all((saco >= 0.0) & (saco <= 1.0))
    for i in range(n_ep):
        assert saco[i] == len({b for a, b in pairs if a == i}) / k


# -- success (line 8) ------------------------------------------------------------------------


def test_success_is_distance_at_most_tau() -> None:
    # achieved (0, 0), desired (3, 4): distance exactly 5
    fo = np.array([[0.0, 0.0, 3.0, 4.0], [0.0, 0.0, 3.0, 4.1], [1.0, 1.0, 1.0, 1.0]])
    got = episode_success(fo, achieved_goal=(0, 2), desired_goal=(2, 4), tau=5.0)
    assert got.tolist() == [True, False, True]
    assert episode_success(fo, achieved_goal=(0, 2), desired_goal=(2, 4), tau=4.999).tolist() == [False, False, True]


def test_success_reads_only_the_goal_slices_of_the_layout() -> None:
    from autorl.data import resolve_task

    layout = resolve_task("FetchPushDense").layout  # achieved 25:28, desired 28:31
    rng = np.random.default_rng(1)
    fo = rng.normal(size=(3, layout.size)) * 100
    fo[:, 28:31] = fo[:, 25:28] + np.array([[0.01, 0, 0], [0.0, 0.2, 0], [0.0, 0.0, -0.049]])
    got = episode_success(fo, achieved_goal=layout.achieved_goal, desired_goal=layout.desired_goal, tau=0.05)
    assert got.tolist() == [True, False, True]


def test_success_rejects_bad_tau_and_slices() -> None:
    fo = np.zeros((1, 4))
    with pytest.raises(DistillError, match="tau"):
        episode_success(fo, achieved_goal=(0, 2), desired_goal=(2, 4), tau=0.0)
    with pytest.raises(DistillError, match="goal slices"):
        episode_success(fo, achieved_goal=(0, 2), desired_goal=(2, 5), tau=1.0)


# -- normalisation and score (lines 10–12) ---------------------------------------------------


def test_minmax_normalisation() -> None:
    assert minmax_normalize([-4.0, -1.0, -2.0, -3.0]).tolist() == pytest.approx([0.0, 1.0, 2 / 3, 1 / 3])


def test_constant_column_normalises_to_zero_not_nan() -> None:
    out = minmax_normalize([0.25, 0.25, 0.25])
    assert out.tolist() == [0.0, 0.0, 0.0]
    assert minmax_normalize([7.0]).tolist() == [0.0]
    assert minmax_normalize([]).tolist() == []


def test_minmax_rejects_nan() -> None:
    with pytest.raises(DistillError, match="non-finite"):
        minmax_normalize([1.0, np.nan])


def test_score_is_weighted_sum_plus_success() -> None:
    got = combined_score([0.0, 1.0, 0.5], [1.0, 0.0, 0.5], [True, False, True], w_tq=2.0, w_saco=0.5)
    assert got.tolist() == [1.5, 2.0, 2.25]
