"""The K-sensitivity figure (autorl.report._k_sensitivity): the info step, then the plotly figure."""

from __future__ import annotations

import pytest

from autorl.distill import KSweepConfig, KSweepPoint, KSweepResult
from autorl.report import k_sensitivity_info, plot_k_sensitivity


def _result(task: str, fp: str, values: list[tuple[int, float, float, bool]]) -> KSweepResult:
    points = tuple(
        KSweepPoint(
            k=k, spread=s, density=d, pareto=p, n_selected=10, n_transitions=400, n_points=400, cache_key=f"key{k}"
        )
        for k, s, d, p in values
    )
    cfg = KSweepConfig(ks=tuple(v[0] for v in values), n_neighbors=50, grid_size=40)
    return KSweepResult(config=cfg, source_fingerprint=fp, task=task, points=points)


REACH = _result(
    "FetchReachDense",
    "aaaa1111",
    [
        (500, 1.0, 9.0, True),
        (1000, 1.5, 8.0, True),
        (2000, 2.0, 8.5, True),
        (4000, 2.5, 3.0, True),
        (5000, 2.4, 2.0, False),
    ],
)


def test_info_orders_the_front_by_spread() -> None:
    info = k_sensitivity_info(REACH)
    (series,) = info.series
    assert series.name == "FetchReachDense"
    assert series.ks == (500, 1000, 2000, 4000, 5000)
    assert series.front_ks == (500, 1000, 2000, 4000)
    assert series.pareto == (True, True, True, True, False)
    assert "50th neighbour" in info.x_title and "40×40 grid" in info.y_title


def test_info_disambiguates_repeated_tasks_and_needs_a_result() -> None:
    other = _result("FetchReachDense", "bbbb2222", [(500, 1.0, 1.0, True)])
    names = [s.name for s in k_sensitivity_info([REACH, other]).series]
    assert names == ["FetchReachDense (aaaa1111)", "FetchReachDense (bbbb2222)"]
    with pytest.raises(ValueError, match="at least one"):
        k_sensitivity_info([])


def test_figure_has_markers_and_a_front_per_series() -> None:
    push = _result("FetchPushDense", "cccc", [(500, 0.5, 4.0, False), (2000, 0.7, 5.0, True)])
    fig = plot_k_sensitivity([REACH, push])
    assert len(fig.data) == 4
    markers, front = fig.data[0], fig.data[1]
    assert list(markers.x) == [1.0, 1.5, 2.0, 2.5, 2.4] and list(markers.y) == [9.0, 8.0, 8.5, 3.0, 2.0]
    assert list(markers.marker.symbol) == ["star"] * 4 + ["circle"]
    assert list(markers.text)[2] == "K=2000"
    assert list(front.x) == [1.0, 1.5, 2.0, 2.5]
    assert list(fig.data[3].x) == [0.7]
    assert "Figure 5" in fig.layout.title.text
    assert "density" in fig.layout.yaxis.title.text and "spread" in fig.layout.xaxis.title.text
    fig.to_json()
