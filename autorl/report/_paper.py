"""The paper's figures 2–5 from a reproduction (Section 5, Appendices B and C).

Split as Optuna's plots are: pure "info" builders turn a
:class:`~autorl.study.ReproduceResult` into plain numbers (tested on their own), then plotly
draws them:

* Figure 2 — :func:`reward_info` / :func:`plot_rewards`: mean reward per configuration with
  the paper's ± std error bars (Appendix A.3), the % change against the baseline, and with
  N ≥ 2 training seeds each seed's mean and the 95 % stratified-bootstrap interval;
* Figure 3 — :func:`cvae_loss_info` / :func:`autorl.report.plot_loss_curves` (the study
  report's loss-curve plot): the CVAE reconstruction-loss curves of the decoupled
  configurations, one line per training seed (the coupled baseline's CVAE trains inside
  d3rlpy's PLAS, which reports no per-step reconstruction loss);
* Figure 4 — :func:`plateau_info` / :func:`plot_plateau`: the CVAE step at each plateau check
  of every adaptive setting (Algorithm 2, lines 5–10; Appendix B) and its speed-up against the
  conservative setting (δ = 3 %, W = 5k);
* Figure 5 — :func:`autorl.report.plot_k_sensitivity` on the reproduction's K sweep.

:func:`write_paper_figures` writes them as HTML (each file opens offline: plotly.js inlined) plus
PNG where kaleido and a Chrome/Chromium are installed (else one notice line), next to the results table.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from autorl._fs import atomic_write_text
from autorl.latent import LossCurve
from autorl.report._html import escape_text, figures_to_html
from autorl.report._k_sensitivity import plot_k_sensitivity
from autorl.report._loss import LossCurveLine, LossCurvesInfo, palette_color, plot_loss_curves
from autorl.report._png import write_pngs
from autorl.reproduce import ReproduceResult

__all__ = [
    "PlateauInfo",
    "PlateauSeries",
    "RewardBar",
    "RewardInfo",
    "cvae_loss_info",
    "paper_figures",
    "plateau_info",
    "plot_plateau",
    "plot_results_table",
    "plot_rewards",
    "reward_info",
    "write_paper_figures",
]

_FIGURE_FILES = {
    "figure2": "figure2-reward.html",
    "figure3": "figure3-cvae-loss.html",
    "figure4": "figure4-plateau-checks.html",
    "figure5": "figure5-k-sensitivity.html",
}


def _subtitle(result: ReproduceResult) -> str:
    p = result.plan
    ev = p.evaluation
    n = result.train_seeds
    return (
        f"{p.task}, {p.scale} scale: T = {p.total_steps}, {p.policy_steps} policy steps, "
        f"{ev['n_seeds']}×{ev['n_episodes']} evaluation, {n} training seed{'s' if n != 1 else ''}"
    )


# -- Figure 2 ------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class RewardBar:
    """One configuration's bar."""

    name: str
    label: str
    mean: float
    std: float
    """The paper's ± (std over the per-eval-seed means, averaged over training seeds)."""
    ci95: tuple[float, float]
    per_train_seed: tuple[float, ...]
    change_pct: float | None
    """% change of the mean against the baseline (positive: better)."""
    std_change_pct: float | None
    p_value: float | None
    test: str | None


@dataclass(frozen=True, kw_only=True)
class RewardInfo:
    """Everything Figure 2 shows."""

    bars: tuple[RewardBar, ...]
    train_seeds: int
    title: str
    subtitle: str
    y_title: str


def reward_info(result: ReproduceResult) -> RewardInfo:
    """Figure 2's numbers, one bar per configuration in the paper's order (Section 5)."""
    bars = []
    for c in result.configurations:
        p = result.plan.configuration(c.name)
        bars.append(
            RewardBar(
                name=c.name,
                label=p.label,
                mean=c.reward_mean,
                std=c.reward_std,
                ci95=c.ci95,
                per_train_seed=c.per_train_seed,
                change_pct=c.change_vs_baseline_pct,
                std_change_pct=c.std_change_vs_baseline_pct,
                p_value=None if c.test is None else c.test.get("p_value"),
                test=None if c.test is None else str(c.test.get("name")),
            )
        )
    return RewardInfo(
        bars=tuple(bars),
        train_seeds=result.train_seeds,
        title=f"Figure 2: performance per configuration ({result.plan.task})",
        subtitle=_subtitle(result),
        y_title="mean episode reward (± std over eval seeds)",
    )


def plot_rewards(info: RewardInfo) -> Any:
    """Bars of mean reward with ± std error bars; dots per training seed and the 95 % CI when N ≥ 2."""
    import plotly.graph_objects as go

    x = [escape_text(b.label) for b in info.bars]
    text = ["baseline" if b.change_pct is None or b.name == "baseline" else f"{b.change_pct:+.2f}%" for b in info.bars]
    fig = go.Figure()
    fig.add_trace(
        go.Bar(
            x=x,
            y=[b.mean for b in info.bars],
            error_y={"type": "data", "array": [b.std for b in info.bars], "visible": True},
            marker_color=[palette_color(i) for i in range(len(info.bars))],
            text=text,
            textposition="outside",
            name="mean ± std (paper's statistic)",
            customdata=[
                [b.std, b.std_change_pct, b.p_value, escape_text(b.test or "–"), b.ci95[0], b.ci95[1]]
                for b in info.bars
            ],
            hovertemplate="%{x}<br>reward %{y:.3f} ± %{customdata[0]:.3f}<br>Δ std %{customdata[1]:+.1f}%"
            "<br>95% CI [%{customdata[4]:.3f}, %{customdata[5]:.3f}]<br>%{customdata[3]} p = %{customdata[2]:.3g}"
            "<extra></extra>",
        )
    )
    if info.train_seeds >= 2:
        fig.add_trace(
            go.Scatter(
                x=[escape_text(b.label) for b in info.bars for _ in b.per_train_seed],
                y=[v for b in info.bars for v in b.per_train_seed],
                mode="markers",
                marker={"color": "black", "size": 7, "symbol": "circle-open"},
                name="per training seed",
            )
        )
        fig.add_trace(
            go.Scatter(
                x=x,
                y=[b.mean for b in info.bars],
                mode="markers",
                marker={"color": "black", "size": 1},
                error_y={
                    "type": "data",
                    "symmetric": False,
                    "array": [b.ci95[1] - b.mean for b in info.bars],
                    "arrayminus": [b.mean - b.ci95[0] for b in info.bars],
                    "color": "black",
                    "thickness": 2,
                    "width": 10,
                },
                name="95% stratified bootstrap CI",
            )
        )
    fig.update_layout(
        title={"text": f"{escape_text(info.title)}<br><sup>{escape_text(info.subtitle)}</sup>"},
        yaxis_title=escape_text(info.y_title),
        xaxis_title="configuration",
        showlegend=True,
        legend={"orientation": "h", "y": -0.25},
    )
    return fig


# -- Figure 3 ------------------------------------------------------------------------------
def _recon_loss(c: Any) -> float | None:
    """A configuration's comparable final loss (same last updates for every run), else the registry's."""
    tail = getattr(c, "recon_tail_loss", None)
    value = c.final_recon_loss if tail is None else tail
    return None if value is None else float(value)


def cvae_loss_info(result: ReproduceResult) -> LossCurvesInfo:
    """Figure 3's curves: every decoupled run's stored reconstruction loss (Section 5.2).

    One line per (configuration, training seed), coloured per configuration as in Figures 2
    and 4, the legend giving the configuration's mean final loss; drawn by
    :func:`~autorl.report.plot_loss_curves` with stop marks and a log axis.
    """
    final = {c.name: _recon_loss(c) for c in result.configurations if c.name != "baseline"}
    curves = []
    for run in result.runs:
        if run.cvae_key is None or not run.loss_curve:
            continue
        label = result.plan.configuration(run.name).label
        f = final.get(run.name)
        curves.append(
            LossCurveLine(
                name=run.name,
                label=label,
                legend=label + ("" if f is None else f" (final {f:.4f})"),
                curve=LossCurve.from_dict(run.loss_curve, last_step=run.cvae_steps or None),
                stop_step=run.cvae_steps,
                stop_reason=run.cvae_stop_reason,
                seed_index=run.seed_index,
                key=run.cvae_key,
            )
        )
    return LossCurvesInfo(
        curves=tuple(curves),
        title=f"Figure 3: CVAE reconstruction loss ({result.plan.task})",
        subtitle=_subtitle(result),
        note="The coupled baseline is not drawn: its CVAE trains inside d3rlpy's PLAS on D_full, "
        "which reports no per-step reconstruction loss.",
        log_y=True,
        stop_marks=True,
        color_offset=1,
    )


# -- Figure 4 ------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class PlateauSeries:
    """One adaptive run's plateau checks."""

    name: str
    label: str
    seed_index: int
    delta_threshold: float
    window: int
    check_steps: tuple[int, ...]
    """CVAE step at each check (Algorithm 2, line 5: every W updates from 2W on)."""
    deltas: tuple[float, ...]
    """Relative improvement Δ at each check (Equation 8)."""
    counters: tuple[int, ...]
    stop_step: int
    stop_reason: str


@dataclass(frozen=True, kw_only=True)
class PlateauInfo:
    """Everything Figure 4 shows."""

    series: tuple[PlateauSeries, ...]
    names: tuple[str, ...]
    labels: tuple[str, ...]
    mean_steps: tuple[float, ...]
    """Mean CVAE steps to stop per adaptive configuration."""
    steps_per_seed: tuple[tuple[int, ...], ...]
    speedup: tuple[float | None, ...]
    """Conservative mean steps / this configuration's (Appendix B)."""
    conservative: str
    title: str
    subtitle: str


def plateau_info(result: ReproduceResult) -> PlateauInfo:
    """Figure 4's numbers from the adaptive runs' plateau checks (Appendix B)."""
    series = []
    for run in result.runs:
        p = result.plan.configuration(run.name)
        if p.kind != "adaptive":
            continue
        checks = run.plateau_checks
        series.append(
            PlateauSeries(
                name=run.name,
                label=p.label,
                seed_index=run.seed_index,
                delta_threshold=float(p.delta or 0.0),
                window=int(p.window or 0),
                check_steps=tuple(int(c["step"]) for c in checks),
                deltas=tuple(float(c["delta"]) if c.get("delta") is not None else float("nan") for c in checks),
                counters=tuple(int(c.get("counter") or 0) for c in checks),
                stop_step=run.cvae_steps,
                stop_reason=run.cvae_stop_reason,
            )
        )
    rows = [c for c in result.configurations if result.plan.configuration(c.name).kind == "adaptive"]
    return PlateauInfo(
        series=tuple(series),
        names=tuple(c.name for c in rows),
        labels=tuple(
            f"{result.plan.configuration(c.name).label} [W={result.plan.configuration(c.name).window}]" for c in rows
        ),
        mean_steps=tuple(c.cvae_steps for c in rows),
        steps_per_seed=tuple(c.cvae_steps_per_seed for c in rows),
        speedup=tuple(c.speedup_vs_conservative for c in rows),
        conservative=result.plan.conservative,
        title=f"Figure 4: CVAE steps at each plateau check ({result.plan.task})",
        subtitle=_subtitle(result),
    )


def plot_plateau(info: PlateauInfo) -> Any:
    """Left: CVAE step at each plateau check (x = check number); right: steps to stop and speed-up."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(
        rows=1,
        cols=2,
        column_widths=[0.6, 0.4],
        subplot_titles=(
            "CVAE step at each plateau check (◆ Δ < δ)",
            f"CVAE steps to stop; speed-up vs {escape_text(info.conservative)}",
        ),
    )
    names = list(info.names)
    for s in info.series:
        i = names.index(s.name) if s.name in names else 0
        below = [d < s.delta_threshold for d in s.deltas]
        label, reason = escape_text(s.label), escape_text(s.stop_reason)
        fig.add_trace(
            go.Scatter(
                x=list(range(1, len(s.check_steps) + 1)),
                y=list(s.check_steps),
                mode="lines+markers",
                line={"color": palette_color(i + 2)},
                marker={"symbol": ["diamond" if b else "circle" for b in below], "size": 8},
                name=label,
                legendgroup=s.name,
                showlegend=s.seed_index == min(t.seed_index for t in info.series if t.name == s.name),
                customdata=[[d, c] for d, c in zip(s.deltas, s.counters, strict=True)],
                hovertemplate=f"{label} seed {s.seed_index}<br>check %{{x}} at step %{{y}}"
                "<br>Δ = %{customdata[0]:.4f}, counter %{customdata[1]}"
                f"<br>stop: {reason} at {s.stop_step}<extra></extra>",
            ),
            row=1,
            col=1,
        )
    text = [
        "reference" if n == info.conservative else ("–" if sp is None else f"{sp:.2f}×")
        for n, sp in zip(info.names, info.speedup, strict=True)
    ]
    fig.add_trace(
        go.Bar(
            x=[escape_text(lab) for lab in info.labels],
            y=list(info.mean_steps),
            marker_color=[palette_color(i + 2) for i in range(len(info.names))],
            text=text,
            textposition="outside",
            showlegend=False,
            hovertemplate="%{x}<br>mean CVAE steps %{y:.0f}<extra></extra>",
        ),
        row=1,
        col=2,
    )
    fig.add_trace(
        go.Scatter(
            x=[escape_text(lab) for lab, steps in zip(info.labels, info.steps_per_seed, strict=True) for _ in steps],
            y=[v for steps in info.steps_per_seed for v in steps],
            mode="markers",
            marker={"color": "black", "symbol": "circle-open", "size": 7},
            name="per training seed",
        ),
        row=1,
        col=2,
    )
    fig.update_xaxes(title_text="plateau check", row=1, col=1)
    fig.update_yaxes(title_text="CVAE step", row=1, col=1)
    fig.update_yaxes(title_text="CVAE steps to stop", row=1, col=2)
    fig.update_layout(
        title={"text": f"{escape_text(info.title)}<br><sup>{escape_text(info.subtitle)}</sup>"},
        legend={"orientation": "h", "y": -0.3},
    )
    return fig


# -- the table and the files ---------------------------------------------------------------
def plot_results_table(result: ReproduceResult) -> Any:
    """The results table as a plotly ``Table`` (the first panel of ``figures.html``)."""
    import plotly.graph_objects as go

    def f(x: float | None, fmt: str = ".3f") -> str:
        return "–" if x is None else format(x, fmt)

    rows = result.configurations
    header = [
        "configuration",
        "W used",
        "reward mean ± std",
        "Δ vs baseline",
        "Δ std",
        "success",
        "CVAE steps",
        "CVAE s",
        "final recon",
        "IQM",
        "95% CI",
        "test p",
    ]
    cells = [
        [escape_text(result.plan.configuration(c.name).label) for c in rows],
        [
            f(result.plan.configuration(c.name).window, "d") if result.plan.configuration(c.name).window else "–"
            for c in rows
        ],
        [f"{c.reward_mean:.3f} ± {c.reward_std:.3f}" for c in rows],
        [f(c.change_vs_baseline_pct, "+.2f") + ("%" if c.change_vs_baseline_pct is not None else "") for c in rows],
        [
            f(c.std_change_vs_baseline_pct, "+.1f") + ("%" if c.std_change_vs_baseline_pct is not None else "")
            for c in rows
        ],
        [f(c.success_rate, ".2f") for c in rows],
        [f"{c.cvae_steps:.0f}" for c in rows],
        [f(c.cvae_seconds, ".1f") for c in rows],
        [f(_recon_loss(c), ".4f") for c in rows],
        [f(c.iqm) for c in rows],
        [f"[{c.ci95[0]:.3f}, {c.ci95[1]:.3f}]" for c in rows],
        ["–" if c.test is None else f"{escape_text(c.test['name'])} {f(c.test.get('p_value'), '.3g')}" for c in rows],
    ]
    fig = go.Figure(go.Table(header={"values": header}, cells={"values": cells}))
    fig.update_layout(
        title={"text": f"Results<br><sup>{escape_text(_subtitle(result))}</sup>"}, height=120 + 35 * len(rows)
    )
    return fig


def _note_figure(text: str) -> Any:
    import plotly.graph_objects as go

    fig = go.Figure()
    fig.add_annotation(text=escape_text(text), showarrow=False, x=0.5, y=0.5, xref="paper", yref="paper")
    fig.update_xaxes(visible=False)
    fig.update_yaxes(visible=False)
    return fig


def paper_figures(result: ReproduceResult) -> dict[str, Any]:
    """``{"figure2": Figure, …, "figure5": Figure}`` for ``result``."""
    if result.k_sweep is not None:
        fig5 = plot_k_sensitivity(result.k_sweep)
    else:
        fig5 = _note_figure(f"K sweep not available: {result.k_sweep_error or 'disabled in the spec'}")
    return {
        "figure2": plot_rewards(reward_info(result)),
        "figure3": plot_loss_curves(cvae_loss_info(result)),
        "figure4": plot_plateau(plateau_info(result)),
        "figure5": fig5,
    }


def write_paper_figures(
    result: ReproduceResult,
    *,
    out_dir: str | os.PathLike[str] | None = None,
    png: bool | None = None,
    notice: Callable[[str], None] | None = None,
) -> dict[str, Path]:
    """Write Figures 2–5 into ``out_dir`` (default ``result.out_dir``).

    Each figure goes to its own HTML file and all of them, after the results table, to
    ``figures.html``; every file inlines plotly.js once, so each opens offline. Unless ``png``
    is False each figure is also saved as PNG through kaleido; where kaleido or a Chrome/Chromium
    is missing, ``notice`` (default: stderr) gets one line saying so and only the HTML is written.

    Returns:
        ``{"figure2": path, …, "figures": path}`` plus ``"figure2_png"``, … when written.
    """
    out = Path(out_dir) if out_dir is not None else result.out_dir
    out.mkdir(parents=True, exist_ok=True)
    figures = paper_figures(result)
    paths: dict[str, Path] = {}
    for key, fig in figures.items():
        path = out / _FIGURE_FILES[key]
        atomic_write_text(path, fig.to_html(include_plotlyjs=True, full_html=True))
        paths[key] = path
    headings = {
        "figure2": "Figure 2: reward per configuration",
        "figure3": "Figure 3: CVAE reconstruction loss",
        "figure4": "Figure 4: CVAE steps at each plateau check, speed-up vs the conservative setting",
        "figure5": "Figure 5: K sensitivity (Appendix C)",
    }
    page = [("Results table", plot_results_table(result))] + [(headings[k], f) for k, f in figures.items()]
    index = out / "figures.html"
    atomic_write_text(index, figures_to_html(page, title=f"PLASDecoupledCVAE reproduction: {_subtitle(result)}"))
    paths["figures"] = index
    if png is not False:
        targets = {key: (fig, out / _FIGURE_FILES[key].replace(".html", ".png")) for key, fig in figures.items()}
        for key, target in write_pngs(targets, notice=notice).items():
            paths[f"{key}_png"] = target
    return paths
