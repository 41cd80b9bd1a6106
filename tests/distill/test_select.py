"""Ranking (Algorithm 1, lines 13–14, 16) and the retention rule n = ⌊α·|unique|⌋ (line 15)."""

from __future__ import annotations

import pytest

from autorl.distill import rank_episodes, retained_count
from autorl.errors import DistillError


def test_successes_come_first_even_when_outscored() -> None:
    # weights > 1 let a failure (score 3.0) outscore every success; it still ranks after them
    score = [1.2, 3.0, 1.9, 0.4, 1.0]
    success = [True, False, True, False, True]
    assert rank_episodes(score, success).tolist() == [2, 0, 4, 1, 3]


def test_ties_break_by_the_key_then_by_position() -> None:
    score = [1.0, 1.0, 1.0, 2.0]
    success = [False, False, False, False]
    assert rank_episodes(score, success).tolist() == [3, 0, 1, 2]
    assert rank_episodes(score, success, tie_break=["c", "a", "b", "z"]).tolist() == [3, 1, 2, 0]
    assert rank_episodes(score, success, tie_break=["b", "a", "b", "z"]).tolist() == [3, 1, 0, 2]


def test_equal_score_success_vs_failure() -> None:
    assert rank_episodes([1.0, 1.0], [False, True]).tolist() == [1, 0]


def test_rank_rejects_nan_and_shape_mismatch() -> None:
    with pytest.raises(DistillError, match="NaN"):
        rank_episodes([float("nan")], [True])
    with pytest.raises(DistillError, match="entries"):
        rank_episodes([1.0, 2.0], [True])


@pytest.mark.parametrize(
    ("alpha", "n", "expected"),
    [
        (1.0, 7, 7),  # α = 1 keeps every unique episode
        (0.5, 7, 3),  # floor
        (0.5, 8, 4),
        (0.29, 100, 29),  # 0.29·100 is 28.999… in binary; read as the decimal
        (0.15, 8, 1),  # tiny α: floor(1.2) = 1
        (0.1, 8, 0),  # tinier: floor(0.8) = 0
        (1e-9, 10**6, 0),
        (0.999, 1000, 999),
    ],
)
def test_retained_count_is_the_floor_rule(alpha: float, n: int, expected: int) -> None:
    assert retained_count(alpha, n) == expected


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.0000001, 2.0, float("nan"), float("inf")])
def test_retained_count_rejects_alpha_outside_the_unit_interval(alpha: float) -> None:
    with pytest.raises(DistillError, match="alpha"):
        retained_count(alpha, 10)
