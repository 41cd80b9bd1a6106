"""autorl.stats against the field's reference, rliable (Agarwal et al. 2021): IQM and stratified-bootstrap CIs.

rliable is a test-only dependency (the ``dev`` extra). A score matrix is ``num_runs × num_tasks``;
rliable's stratified bootstrap resamples runs within each task, which is :func:`autorl.stats.bootstrap_ci`
with one group per task column.
"""

from __future__ import annotations

import numpy as np
import pytest

from autorl.stats import bootstrap_ci, iqm

rliable = pytest.importorskip("rliable", reason="rliable is a test-only dependency (pip install -e '.[dev]')")


def _matrices() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [
        rng.normal(-2.0, 0.5, size=(5, 1)),  # 5 training seeds, one task: the reproduction's shape
        rng.normal([-10.0, -3.0, 0.0, 5.0], 1.0, size=(10, 4)),  # tasks on different scales: strata matter
        np.concatenate([rng.normal(0.0, 1.0, size=(9, 3)), np.full((1, 3), 25.0)]),  # an outlier run
    ]


@pytest.mark.parametrize("scores", _matrices(), ids=["5x1", "10x4", "outlier"])
def test_iqm_equals_rliables_aggregate_iqm(scores: np.ndarray) -> None:
    from rliable import metrics

    assert iqm(scores.reshape(-1)) == pytest.approx(float(metrics.aggregate_iqm(scores)), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("scores", _matrices(), ids=["5x1", "10x4", "outlier"])
@pytest.mark.parametrize("which", ["mean", "iqm"])
def test_stratified_bootstrap_ci_agrees_with_rliable(scores: np.ndarray, which: str) -> None:
    """Same matrix, same statistic, 20,000 replicates each at fixed seeds: the CI ends agree within bootstrap noise."""
    from rliable import library, metrics

    ref_stat = metrics.aggregate_iqm if which == "iqm" else metrics.aggregate_mean
    ours_stat = iqm if which == "iqm" else (lambda x: float(np.mean(x)))
    # rliable's StratifiedBootstrap.update_indices draws from the *global* np.random and ignores
    # random_state (its arch parent only seeds its own generator), so seed and restore the global one
    state = np.random.get_state()  # noqa: NPY002 (the global RNG rliable draws from)
    np.random.seed(0)  # noqa: NPY002
    try:
        _, intervals = library.get_interval_estimates(
            {"x": scores},
            lambda s: np.array([ref_stat(s)]),
            reps=20_000,
            random_state=np.random.RandomState(0),
        )
    finally:
        np.random.set_state(state)  # noqa: NPY002
    ref_lo, ref_hi = (float(v) for v in intervals["x"][:, 0])
    lo, hi = bootstrap_ci(
        [scores[:, j] for j in range(scores.shape[1])],
        statistic=ours_stat,
        n_resamples=20_000,
        rng=np.random.default_rng(0),
    )
    # bootstrap noise of a 2.5% quantile at 20k replicates is well under 3% of the interval's width
    tol = 0.03 * (ref_hi - ref_lo)
    assert lo == pytest.approx(ref_lo, abs=tol)
    assert hi == pytest.approx(ref_hi, abs=tol)
