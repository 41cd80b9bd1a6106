from __future__ import annotations

import numpy as np
import pytest

from autorl.stats import bootstrap_ci, iqm, mann_whitney, mean_std, percent_change, welch_t


def test_mean_std_is_population_std() -> None:
    ms = mean_std([1.0, 2.0, 3.0, 4.0])
    assert ms.mean == 2.5
    assert ms.std == pytest.approx(np.sqrt(1.25))
    assert ms.n == 4


def test_iqm_drops_the_outer_quartiles() -> None:
    assert iqm([0, 1, 2, 3, 4, 5, 6, 100]) == pytest.approx(np.mean([2, 3, 4, 5]))


def test_percent_change_with_negative_rewards() -> None:
    assert percent_change(-8.0, -10.0) == pytest.approx(20.0)
    assert percent_change(-12.0, -10.0) == pytest.approx(-20.0)


def test_bootstrap_ci_brackets_the_mean_and_is_deterministic() -> None:
    groups = [np.arange(10.0), np.arange(10.0) + 5]
    a = bootstrap_ci(groups, rng=np.random.default_rng(0), n_resamples=500)
    b = bootstrap_ci(groups, rng=np.random.default_rng(0), n_resamples=500)
    assert a == b
    assert a[0] < 7.0 < a[1]


def test_tests_detect_a_clear_difference() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 1, 30), rng.normal(3, 1, 30)
    assert welch_t(x, y).p_value < 1e-6
    assert mann_whitney(x, y).p_value < 1e-6
    assert welch_t(x, x + 1e-9 * rng.normal(size=30)).p_value > 0.5


def test_regret_and_selection_quality_follow_dope() -> None:
    from autorl.stats import regret_at_k, selection_quality

    truth = [10.0, 8.0, 6.0, 4.0, 0.0]
    assert regret_at_k([5, 4, 3, 2, 1], truth, 1) == 0.0  # a perfect ranking
    assert regret_at_k([1, 2, 3, 4, 5], truth, 1) == 10.0  # picks the worst
    assert regret_at_k([1, 2, 3, 4, 5], truth, 3) == 4.0  # best of its top 3 is truth 6
    q = selection_quality([0, 5, 4, 1, 2], truth)
    assert q.regret_at_1 == 2.0 and q.normalized_regret_at_1 == 0.2 and q.top1_in_true_top3
    assert q.regret_at_3 == 2.0 and q.n == 5
    assert selection_quality([1, 2, 3, 4, 5], truth).spearman.rho == pytest.approx(-1.0)
    assert not selection_quality([1, 2, 3, 5, 4], truth).top1_in_true_top3


def test_welch_detectable_difference_has_the_power_it_claims() -> None:
    """Simulated tests at the returned difference reject at the stated rate.

    Equal spreads: the pooled t-test has exactly 80 % power there. Welch's test estimates its df
    from the samples, which costs a little power at n = 5 (simulated 0.78-0.79): the plug-in
    calculation is slightly optimistic, by a known and small amount.
    """
    from scipy import stats as sps

    from autorl.stats import welch_detectable_difference

    rng = np.random.default_rng(0)
    for std_a, std_b, n in ((1.0, 1.0, 5), (0.3, 1.4, 5), (1.0, 1.0, 3)):
        d = welch_detectable_difference(std_a, std_b, n, n, alpha=0.05, power=0.8)
        assert d is not None and d > 0
        a = rng.normal(d, std_a, size=(20_000, n))
        b = rng.normal(0.0, std_b, size=(20_000, n))
        welch = (sps.ttest_ind(a, b, axis=1, equal_var=False).pvalue < 0.05).mean()
        if std_a == std_b:
            pooled = (sps.ttest_ind(a, b, axis=1, equal_var=True).pvalue < 0.05).mean()
            assert abs(pooled - 0.8) < 0.01, (n, pooled)
        if n == 5:
            assert 0.76 < welch < 0.81, (std_a, std_b, welch)
        # more power needs a larger difference; a larger design detects a smaller one
        assert welch_detectable_difference(std_a, std_b, n, n, power=0.9) > d
        assert welch_detectable_difference(std_a, std_b, 4 * n, 4 * n) < d


def test_welch_detectable_difference_matches_the_pooled_t_power_of_statsmodels() -> None:
    """Equal spreads and sizes: Welch's df is 2n − 2, so the answer is statsmodels' Cohen's d × std."""
    power = pytest.importorskip("statsmodels.stats.power")
    from autorl.stats import welch_detectable_difference

    for n in (2, 3, 5, 10, 50):
        ref = power.TTestIndPower().solve_power(nobs1=n, alpha=0.05, power=0.8, ratio=1.0)
        assert welch_detectable_difference(0.7, 0.7, n, n) == pytest.approx(0.7 * ref, rel=1e-5)
    assert welch_detectable_difference(1.0, 1.0, 1, 5) is None
    assert welch_detectable_difference(0.0, 0.0, 5, 5) == 0.0
