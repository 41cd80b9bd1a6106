"""The one CVAE loss-curve plot: the study report's and the paper's Figure 3.

Split as the other figures are: a pure "info" (:class:`LossCurvesInfo`, one
:class:`LossCurveLine` per CVAE) that a builder fills — :func:`loss_curves_info` from registry
artifacts (``autorl report``), :func:`autorl.report.cvae_loss_info` from a reproduction's run
files (Figure 3) — then :func:`plot_loss_curves` draws it. Every point's step comes from
:class:`autorl.latent.LossCurve` (a block mean is drawn at its block's last update), so both
figures put the same artifact's curve at the same x values.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from autorl.latent import CVAEArtifact, LossCurve
from autorl.report._html import escape_text

__all__ = ["PALETTE", "LossCurveLine", "LossCurvesInfo", "loss_curves_info", "palette_color", "plot_loss_curves"]

PALETTE = ("#636efa", "#ef553b", "#00cc96", "#ab63fa", "#ffa15a", "#19d3f3", "#ff6692", "#b6e880")
"""The reports' colours (plotly's default sequence), indexed per configuration across figures."""


def palette_color(i: int) -> str:
    """Colour ``i`` of :data:`PALETTE` (cycling)."""
    return PALETTE[i % len(PALETTE)]


@dataclass(frozen=True, kw_only=True)
class LossCurveLine:
    """One CVAE's line: lines with the same ``name`` share a colour and one legend entry."""

    name: str
    """Group: a configuration (Figure 3) or an artifact's label (study report)."""
    label: str
    """Human-readable group name (hover text)."""
    curve: LossCurve
    """The points (block means at their block's last step)."""
    stop_step: int
    """Update the training stopped at (where the stop mark goes)."""
    stop_reason: str = ""
    """``plateau``, ``max_steps`` or ``fixed``."""
    seed_index: int | None = None
    """Training seed of this line (Figure 3); None when a group has one line."""
    legend: str | None = None
    """Legend text of the group (default: ``label``)."""
    key: str | None = None
    """Registry key of the CVAE."""

    @property
    def steps(self) -> tuple[int, ...]:
        return self.curve.steps

    @property
    def recon(self) -> tuple[float, ...]:
        return self.curve.recon


@dataclass(frozen=True, kw_only=True)
class LossCurvesInfo:
    """Everything the loss-curve plot shows."""

    curves: tuple[LossCurveLine, ...]
    title: str
    subtitle: str = ""
    note: str = ""
    log_y: bool = True
    """Logarithmic loss axis."""
    stop_marks: bool = False
    """Mark each line's stop step (× at the last point's loss)."""
    color_offset: int = 0
    """Palette index of the first group (Figure 3 leaves the baseline's colour free)."""


def loss_curves_info(
    artifacts: Mapping[str, CVAEArtifact],
    *,
    max_points: int | None = None,
    title: str = "CVAE reconstruction loss",
    stop_marks: bool = False,
) -> LossCurvesInfo:
    """The study report's curves, one line per ``{label: artifact}`` entry.

    Args:
        artifacts: Label → artifact (the report labels them by key prefix).
        max_points: Downsample each curve to at most this many points (None: all stored).
        title: Figure title.
        stop_marks: Mark where each training stopped.
    """
    lines = []
    for label, art in artifacts.items():
        curve = art.loss_curve(max_points)
        lines.append(
            LossCurveLine(
                name=label,
                label=label,
                legend=f"{label} ({art.stop_reason})" if art.stop_reason else label,
                curve=curve,
                stop_step=art.steps or curve.last_step,
                stop_reason=art.stop_reason,
                key=art.key,
            )
        )
    return LossCurvesInfo(curves=tuple(lines), title=title, stop_marks=stop_marks)


def plot_loss_curves(info: LossCurvesInfo) -> Any:
    """Reconstruction loss against CVAE gradient step: one colour and legend entry per group,
    one line per CVAE (per training seed), optional stop marks, log y by default."""
    import plotly.graph_objects as go

    fig = go.Figure()
    names = list(dict.fromkeys(c.name for c in info.curves))
    first_seed = {n: min((c.seed_index or 0) for c in info.curves if c.name == n) for n in names}
    for line in info.curves:
        color = palette_color(names.index(line.name) + info.color_offset)
        label, legend = escape_text(line.label), escape_text(line.legend or line.label)
        reason = escape_text(line.stop_reason) if line.stop_reason else ""
        who = label if line.seed_index is None else f"{label} seed {line.seed_index}"
        stop = f"stop: {reason} at {line.stop_step}" if reason else f"stop at {line.stop_step}"
        fig.add_trace(
            go.Scatter(
                x=list(line.steps),
                y=list(line.recon),
                mode="lines",
                line={"color": color, "width": 1.5},
                name=legend,
                legendgroup=line.name,
                showlegend=(line.seed_index or 0) == first_seed[line.name],
                hovertemplate=f"{who}<br>step %{{x}}<br>recon %{{y:.4f}}<br>{stop}<extra></extra>",
            )
        )
        if info.stop_marks and line.steps:
            fig.add_trace(
                go.Scatter(
                    x=[line.stop_step],
                    y=[line.recon[-1]],
                    mode="markers",
                    marker={"color": color, "size": 8, "symbol": "x"},
                    name=f"{legend} stop",
                    legendgroup=line.name,
                    showlegend=False,
                    hovertemplate=f"{who}: stopped ({reason}) at {line.stop_step}<extra></extra>",
                )
            )
    blocks = any(c.curve.every > 1 for c in info.curves)
    extra = escape_text(". ".join(t for t in (info.subtitle, info.note) if t))
    fig.update_layout(
        title={"text": escape_text(info.title) + (f"<br><sup>{extra}</sup>" if extra else "")},
        xaxis_title="CVAE gradient step",
        yaxis_title="reconstruction loss (MSE" + (", block means)" if blocks else ")"),
        yaxis_type="log" if info.log_y else "linear",
    )
    return fig
