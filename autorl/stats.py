"""Pure statistics shared by the study and report stages.

Low in the house (imports nothing from autorl) so that nothing needs to import upwards:
mean ± std over seeds (the paper's statistic, Appendix A.3), the interquartile mean, stratified
bootstrap confidence intervals over training seeds (rliable's recommendation), t-intervals,
two-sample significance tests (Welch's t, Mann–Whitney U) and Welch's detectable difference at a
given power, Spearman's rank correlation via SciPy, and
DOPE's off-policy selection metrics (regret@k, top-k hits).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "Correlation",
    "MeanStd",
    "SelectionQuality",
    "TestResult",
    "bootstrap_ci",
    "iqm",
    "mann_whitney",
    "mean_std",
    "percent_change",
    "regret_at_k",
    "selection_quality",
    "spearman",
    "t_interval",
    "welch_detectable_difference",
    "welch_t",
]

ArrayLike = Sequence[float] | npt.NDArray[np.floating]


@dataclass(frozen=True, kw_only=True)
class MeanStd:
    """Mean and population standard deviation (``ddof=0``, as numpy and the paper report)."""

    mean: float
    std: float
    n: int


def mean_std(values: ArrayLike) -> MeanStd:
    """Mean ± std of ``values`` (e.g. the 10 per-seed mean rewards of one checkpoint)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("mean_std of an empty sequence")
    return MeanStd(mean=float(x.mean()), std=float(x.std()), n=int(x.size))


def iqm(values: ArrayLike) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy's 25%-trimmed mean)."""
    from scipy import stats

    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("iqm of an empty sequence")
    return float(stats.trim_mean(x, 0.25))


def percent_change(value: float, baseline: float) -> float:
    """100 · (value − baseline) / |baseline| (rewards are negative on Fetch dense tasks)."""
    if baseline == 0:
        return float("nan")
    return 100.0 * (value - baseline) / abs(baseline)


def bootstrap_ci(
    groups: Sequence[ArrayLike],
    *,
    statistic: Callable[[npt.NDArray[np.float64]], float] = lambda x: float(np.mean(x)),
    n_resamples: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator,
) -> tuple[float, float]:
    """Stratified bootstrap CI of ``statistic`` over the pooled groups.

    Each resample draws, within every group (stratum, e.g. one training seed's evaluation
    episodes), as many values as the group has, with replacement, then pools them.

    Args:
        groups: one array per stratum.
        statistic: maps the pooled resample to a number (mean, IQM, …).
        n_resamples: bootstrap replicates.
        confidence: two-sided level.
        rng: the only source of randomness.
    """
    arrays = [np.asarray(g, dtype=np.float64) for g in groups if len(g) > 0]
    if not arrays:
        raise ValueError("bootstrap_ci needs at least one non-empty group")
    stats = np.empty(n_resamples)
    for b in range(n_resamples):
        pooled = np.concatenate([a[rng.integers(0, a.size, size=a.size)] for a in arrays])
        stats[b] = statistic(pooled)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


@dataclass(frozen=True, kw_only=True)
class TestResult:
    """A two-sample test of a configuration against the baseline."""

    test: str
    statistic: float
    p_value: float


def welch_t(a: ArrayLike, b: ArrayLike) -> TestResult:
    """Welch's unequal-variance t-test (two-sided)."""
    from scipy import stats

    res = stats.ttest_ind(np.asarray(a, float), np.asarray(b, float), equal_var=False)
    return TestResult(test="welch_t", statistic=float(res.statistic), p_value=float(res.pvalue))


def welch_detectable_difference(
    std_a: float,
    std_b: float,
    n_a: int,
    n_b: int,
    *,
    alpha: float = 0.05,
    power: float = 0.8,
) -> float | None:
    """Smallest true difference of means that Welch's two-sided test detects with probability ``power``.

    The design's sensitivity, from the observed spreads: with standard error
    ``se = sqrt(std_a²/n_a + std_b²/n_b)`` and Welch–Satterthwaite degrees of freedom ``df``, the
    test statistic at a true difference ``d`` is noncentral t with noncentrality ``d / se``; the
    answer solves ``P(|T| > t_{1-α/2, df}) = power`` for ``d`` (exact, not the normal
    approximation). This is the usual plug-in calculation (statsmodels' ``TTestIndPower`` for
    equal spreads): the observed spreads stand in for the true ones, and the test's own df
    estimate is not modelled, so at n = 5 a simulated Welch test rejects in ~78 % rather than
    80 % of cases at the returned difference. A "not significant" result leaves differences of
    about this size or more unlikely, and says nothing about smaller ones. ``None`` for fewer
    than 2 values in either sample.

    Example:
        >>> round(welch_detectable_difference(1.0, 1.0, 5, 5), 3)  # Cohen's d ≈ 2.0 at n = 5 per arm
        2.024
        >>> welch_detectable_difference(1.0, 1.0, 1, 5) is None
        True
    """
    from scipy import optimize, stats

    if n_a < 2 or n_b < 2:
        return None
    if not (0 < alpha < 1 and 0 < power < 1):
        raise ValueError(f"alpha and power must lie in (0, 1), got {alpha}, {power}")
    va, vb = float(std_a) ** 2 / n_a, float(std_b) ** 2 / n_b
    se = float(np.sqrt(va + vb))
    if se == 0.0:
        return 0.0
    df = (va + vb) ** 2 / (va**2 / (n_a - 1) + vb**2 / (n_b - 1))
    crit = float(stats.t.ppf(1.0 - alpha / 2.0, df))

    def shortfall(d: float) -> float:
        nc = d / se
        p = float(stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc))
        return (1.0 if np.isnan(p) else p) - power  # SciPy's nct returns NaN far in the tail

    hi = se * (crit + 3.0)
    while shortfall(hi) < 0:
        hi *= 1.5
    return float(optimize.brentq(shortfall, 0.0, hi, xtol=1e-10 * se))


def mann_whitney(a: ArrayLike, b: ArrayLike) -> TestResult:
    """Mann–Whitney U test (two-sided)."""
    from scipy import stats

    res = stats.mannwhitneyu(np.asarray(a, float), np.asarray(b, float), alternative="two-sided")
    return TestResult(test="mann_whitney_u", statistic=float(res.statistic), p_value=float(res.pvalue))


def t_interval(values: ArrayLike, confidence: float = 0.95) -> tuple[float, float] | None:
    """Two-sided Student-t interval of the mean (``None`` for fewer than 2 values).

    Example:
        >>> lo, hi = t_interval([1.0, 2.0, 3.0])
        >>> round(lo, 3), round(hi, 3)
        (-0.484, 4.484)
    """
    from scipy import stats

    a = np.asarray(values, dtype=np.float64)
    if a.size < 2:
        return None
    half = float(stats.t.ppf(0.5 + confidence / 2, a.size - 1)) * float(a.std(ddof=1)) / float(np.sqrt(a.size))
    m = float(a.mean())
    return (m - half, m + half)


@dataclass(frozen=True, kw_only=True)
class Correlation:
    """A rank correlation and its two-sided p-value."""

    rho: float
    p_value: float


def spearman(x: ArrayLike, y: ArrayLike) -> Correlation:
    """Spearman's ρ between ``x`` and ``y`` (SciPy)."""
    from scipy import stats

    res = stats.spearmanr(np.asarray(x, float), np.asarray(y, float))
    return Correlation(rho=float(res.statistic), p_value=float(res.pvalue))


@dataclass(frozen=True, kw_only=True)
class SelectionQuality:
    """How well ``scores`` pick policies whose true values are ``truth`` (DOPE, Fu et al. 2021)."""

    n: int
    spearman: Correlation
    regret_at_1: float
    """Best true value overall minus the best true value among the top 1 by score."""
    regret_at_3: float
    normalized_regret_at_1: float
    """Regret divided by the spread of true values (max − min): 0 is perfect, 1 picked the worst."""
    normalized_regret_at_3: float
    top1_in_true_top3: bool
    """Whether the policy the scores rank first is among the three truly best."""


def regret_at_k(scores: ArrayLike, truth: ArrayLike, k: int) -> float:
    """max(truth) − max(truth over the k highest ``scores``) (ties in score: the first listed wins)."""
    s, t = np.asarray(scores, float), np.asarray(truth, float)
    if s.shape != t.shape or s.size == 0:
        raise ValueError(f"scores and truth must be non-empty and of one length, got {s.size} and {t.size}")
    top = np.argsort(-s, kind="stable")[: max(1, int(k))]
    return float(t.max() - t[top].max())


def selection_quality(scores: ArrayLike, truth: ArrayLike) -> SelectionQuality:
    """Spearman ρ, regret@1/@3 (raw and normalised by the truth's range) and the top-1-in-top-3 hit."""
    s, t = np.asarray(scores, float), np.asarray(truth, float)
    spread = float(t.max() - t.min()) if t.size else 0.0
    r1, r3 = regret_at_k(s, t, 1), regret_at_k(s, t, 3)
    best = int(np.argsort(-s, kind="stable")[0])
    true_top3 = set(np.argsort(-t, kind="stable")[:3].tolist())
    return SelectionQuality(
        n=int(s.size),
        spearman=spearman(s, t),
        regret_at_1=r1,
        regret_at_3=r3,
        normalized_regret_at_1=r1 / spread if spread else 0.0,
        normalized_regret_at_3=r3 / spread if spread else 0.0,
        top1_in_true_top3=best in true_top3,
    )
