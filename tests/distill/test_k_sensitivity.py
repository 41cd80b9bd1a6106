"""K sensitivity (Appendix C): spread, PCA-2D bin density, Pareto marks, the sweep and its JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from autorl.data import OfflineDataset, make_synthetic_dataset
from autorl.distill import (
    DistillConfig,
    KSweepConfig,
    KSweepResult,
    bin_density,
    distill_cache_key,
    knn_spread,
    pareto_optimal,
    pca_2d,
    standardize,
    sweep_k,
)
from autorl.errors import ConfigError, DistillError


def test_standardize_with_a_constant_column() -> None:
    x = standardize([[1.0, 5.0, 0.0], [3.0, 5.0, 4.0], [5.0, 5.0, 8.0]])
    s = np.sqrt(8 / 3)
    np.testing.assert_allclose(x, [[-2 / s, 0.0, -1.224744871], [0.0, 0.0, 0.0], [2 / s, 0.0, 1.224744871]])
    assert np.all(np.isfinite(x))


def test_knn_spread_hand_computed() -> None:
    pts = [[0.0], [1.0], [3.0]]
    # 1st neighbour: 1, 1, 2 → 4/3 ; 2nd neighbour: 3, 2, 3 → 8/3 (a point is not its own neighbour)
    assert knn_spread(pts, n_neighbors=1) == pytest.approx(4 / 3)
    assert knn_spread(pts, n_neighbors=2) == pytest.approx(8 / 3)
    with pytest.raises(DistillError, match="n_neighbors=3"):
        knn_spread(pts, n_neighbors=3)


def test_pca_2d_finds_the_leading_axes_with_a_fixed_sign() -> None:
    rng = np.random.default_rng(0)
    t = rng.normal(size=500)
    u = rng.normal(size=500) * 0.1
    x = np.stack([3 * t, u, np.zeros(500)], axis=1) @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
    p = pca_2d(x)
    assert p.shape == (500, 2)
    assert abs(np.corrcoef(p[:, 0], t)[0, 1]) > 0.999
    assert abs(np.corrcoef(p[:, 1], u)[0, 1]) > 0.999
    # the sign convention makes the projection independent of row order (eigh's sign is arbitrary)
    np.testing.assert_allclose(pca_2d(x[::-1]), pca_2d(x)[::-1], atol=1e-9)


def test_bin_density_hand_computed() -> None:
    pts = [[0.0, 0.0], [0.1, 0.1], [0.0, 0.0], [1.0, 1.0], [1.0, 0.0]]
    # 2×2 grid over [0, 1]²: bin (0,0) holds 3, (1,1) 1, (1,0) 1 → 5 / 3 active bins
    assert bin_density(pts, grid_size=2) == pytest.approx(5 / 3)
    assert bin_density(pts, grid_size=1) == 5.0
    with pytest.raises(DistillError, match="grid_size"):
        bin_density(pts, grid_size=0)


def test_pareto_marks_maximise_both() -> None:
    spread = [1.0, 2.0, 3.0, 2.0, 3.0, 0.5]
    density = [5.0, 4.0, 1.0, 3.0, 1.0, 5.0]
    # (2,3) is dominated by (2,4); (0.5,5) by (1,5); the two equal points (3,1) are both optimal
    assert pareto_optimal(spread, density).tolist() == [True, True, True, False, True, False]


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"ks": ()}, "^KSweepConfig.ks: "),
        ({"ks": (500, 500)}, "distinct"),
        ({"ks": (0, 10)}, "^KSweepConfig.ks: "),
        ({"n_neighbors": 0}, "^KSweepConfig.n_neighbors: "),
        ({"grid_size": 0}, "^KSweepConfig.grid_size: "),
        ({"max_points": 50}, "^KSweepConfig.max_points: must be an integer > 50, got 50"),
        ({"seed": -1}, "^KSweepConfig.seed: "),
    ],
)
def test_sweep_config_validation(fields: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        KSweepConfig(**fields)


def test_sweep_defaults_are_the_papers() -> None:
    cfg = KSweepConfig()
    assert cfg.ks == (500, 1000, 2000, 4000, 5000)
    assert cfg.n_neighbors == 50 and cfg.distill.alpha == 0.5


@pytest.fixture
def ds() -> OfflineDataset:
    return make_synthetic_dataset(n_episodes=24, max_length=20, seed=9)


def test_sweep_scores_each_k_and_round_trips(ds: OfflineDataset, tmp_path: Path) -> None:
    cfg = KSweepConfig(ks=(16, 2, 8), n_neighbors=5, grid_size=8, max_points=60, distill=DistillConfig(alpha=0.5))
    res = sweep_k(ds, cfg, cache_dir=tmp_path, progress=False)
    assert [p.k for p in res.points] == [16, 2, 8]
    assert all(p.n_points == 60 and p.n_transitions > 60 for p in res.points)  # subsampled
    flags = pareto_optimal([p.spread for p in res.points], [p.density for p in res.points])
    assert [p.pareto for p in res.points] == flags.tolist()
    assert any(p.pareto for p in res.points)
    for p in res.points:
        assert p.cache_key == distill_cache_key(ds.fingerprint(), DistillConfig(alpha=0.5, k=p.k))
        assert (tmp_path / p.cache_key / "result.json").is_file()
    text = json.dumps(res.to_dict(), allow_nan=False)
    back = KSweepResult.from_dict(json.loads(text))
    assert back == res
    assert json.loads(text)["pareto_ks"] == list(res.pareto_ks)


def test_sweep_is_deterministic(ds: OfflineDataset) -> None:
    cfg = KSweepConfig(ks=(3, 6), n_neighbors=4, grid_size=5, max_points=80)
    assert sweep_k(ds, cfg, progress=False) == sweep_k(ds, cfg, progress=False)


def test_sweep_rejects_a_k_beyond_the_pairs(ds: OfflineDataset) -> None:
    with pytest.raises(DistillError, match=r"^DistillConfig.k: must be ≤ .*got 100000"):
        sweep_k(ds, KSweepConfig(ks=(2, 100_000), n_neighbors=4), progress=False)
