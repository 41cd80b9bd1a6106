"""The K-sensitivity figure (Appendix C, Figure 5): average bin density against k-NN spread.

Split as Optuna's plots are: :func:`k_sensitivity_info` turns one or more
:class:`autorl.distill.KSweepResult` into plain numbers (tested on its own), and
:func:`plot_k_sensitivity` draws them with plotly. One series per sweep (e.g. per task), each
K a labelled marker; the Pareto-optimal Ks are drawn as stars joined by a dashed front.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from autorl.distill import KSweepResult
from autorl.report._html import escape_text

__all__ = ["KSensitivityInfo", "KSensitivitySeries", "k_sensitivity_info", "plot_k_sensitivity"]


@dataclass(frozen=True, kw_only=True)
class KSensitivitySeries:
    """One sweep's points, in the sweep's K order."""

    name: str
    """Legend label (the task, disambiguated by fingerprint when repeated)."""
    ks: tuple[int, ...]
    spread: tuple[float, ...]
    density: tuple[float, ...]
    pareto: tuple[bool, ...]
    front_ks: tuple[int, ...]
    """Pareto-optimal Ks ordered by ascending spread (the dashed line)."""


@dataclass(frozen=True, kw_only=True)
class KSensitivityInfo:
    """Everything the figure shows, as plain numbers."""

    series: tuple[KSensitivitySeries, ...]
    x_title: str
    y_title: str
    title: str


def k_sensitivity_info(results: KSweepResult | Sequence[KSweepResult]) -> KSensitivityInfo:
    """The figure's data: one series per sweep, Pareto fronts ordered by spread."""
    sweeps = [results] if isinstance(results, KSweepResult) else list(results)
    if not sweeps:
        raise ValueError("k_sensitivity_info needs at least one KSweepResult")
    tasks = [r.task for r in sweeps]
    series = []
    for r in sweeps:
        name = r.task if tasks.count(r.task) == 1 else f"{r.task} ({r.source_fingerprint[:8]})"
        front = sorted((p for p in r.points if p.pareto), key=lambda p: (p.spread, -p.density))
        series.append(
            KSensitivitySeries(
                name=name,
                ks=tuple(p.k for p in r.points),
                spread=tuple(p.spread for p in r.points),
                density=tuple(p.density for p in r.points),
                pareto=tuple(p.pareto for p in r.points),
                front_ks=tuple(p.k for p in front),
            )
        )
    knn = {r.config.n_neighbors for r in sweeps}
    grid = {r.config.grid_size for r in sweeps}
    knn_txt = f"{next(iter(knn))}th" if len(knn) == 1 else "k-th"
    grid_txt = f"{next(iter(grid))}×{next(iter(grid))} grid" if len(grid) == 1 else "grid"
    return KSensitivityInfo(
        series=tuple(series),
        x_title=f"k-NN spread (mean distance to the {knn_txt} neighbour, standardised)",
        y_title=f"average bin density (PCA-2D, {grid_txt})",
        title="Sensitivity to the cluster count K (Appendix C, Figure 5)",
    )


def plot_k_sensitivity(results: KSweepResult | Sequence[KSweepResult]) -> Any:
    """A plotly ``Figure`` of density vs spread with the Pareto-optimal Ks marked.

    Example:
        >>> from autorl.data import make_synthetic_dataset
        >>> from autorl.distill import KSweepConfig, sweep_k
        >>> ds = make_synthetic_dataset(n_episodes=16, seed=0)
        >>> res = sweep_k(ds, KSweepConfig(ks=(4, 8), n_neighbors=5, grid_size=10), progress=False)
        >>> len(plot_k_sensitivity(res).data)
        2
    """
    import plotly.graph_objects as go
    from plotly.colors import qualitative

    info = k_sensitivity_info(results)
    fig = go.Figure()
    palette = qualitative.Plotly
    for i, s in enumerate(info.series):
        color = palette[i % len(palette)]
        name = escape_text(s.name)
        fig.add_trace(
            go.Scatter(
                x=list(s.spread),
                y=list(s.density),
                mode="markers+text",
                name=name,
                legendgroup=s.name,
                text=[f"K={k}" for k in s.ks],
                textposition="top center",
                marker={
                    "color": color,
                    "size": [16 if p else 10 for p in s.pareto],
                    "symbol": ["star" if p else "circle" for p in s.pareto],
                    "line": {"width": 1, "color": "black"},
                },
                customdata=[[k, "yes" if p else "no"] for k, p in zip(s.ks, s.pareto, strict=True)],
                hovertemplate="K=%{customdata[0]}<br>spread=%{x:.4g}<br>density=%{y:.4g}"
                "<br>Pareto-optimal: %{customdata[1]}<extra>%{fullData.name}</extra>",
            )
        )
        by_k = dict(zip(s.ks, zip(s.spread, s.density, strict=True), strict=True))
        fig.add_trace(
            go.Scatter(
                x=[by_k[k][0] for k in s.front_ks],
                y=[by_k[k][1] for k in s.front_ks],
                mode="lines",
                name=f"{name} Pareto front",
                legendgroup=s.name,
                line={"color": color, "dash": "dash"},
                hoverinfo="skip",
            )
        )
    fig.update_layout(
        title=escape_text(info.title),
        xaxis_title=escape_text(info.x_title),
        yaxis_title=escape_text(info.y_title),
        template="plotly_white",
        legend_title_text="dataset",
    )
    return fig
