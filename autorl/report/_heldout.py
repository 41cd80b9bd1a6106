"""Held-out checks of a study's result: tuning vs test score, and retraining intervals.

Split as the other figures are: pure "info" builders (plain numbers, tested on their own),
then plotly draws them.

* :func:`heldout_info` / :func:`plot_heldout` — each tested trial's score on the tuning seeds
  (what Optuna selected on) against its score on the held-out test seeds, with the test
  std as error bars, the diagonal (no optimism) and the best trial on the test seeds marked;
* :func:`retrain_info` (from :class:`~autorl.study.RetrainResult`\\ s) or
  :func:`retrain_info_from_trials` (from the trials' ``retrain_*`` user attrs) /
  :func:`plot_retrain` — each retrained trial's test reward per fresh training seed, their mean
  with its 95 % t-interval, and the score the study reported for it;
* :func:`heldout_figures` — both, for :func:`~autorl.report.write_study_report`, when the
  study's trials hold those attrs; :func:`write_retrain_figure` — the ``autorl retrain`` page.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from autorl._fs import atomic_write_text
from autorl.report._html import escape_text, figures_to_html
from autorl.report._loss import palette_color

if TYPE_CHECKING:
    import optuna
    from optuna.trial import FrozenTrial

    from autorl.study import RetrainResult, TestSummary

__all__ = [
    "HeldoutInfo",
    "HeldoutPoint",
    "RetrainInfo",
    "RetrainInterval",
    "heldout_figures",
    "heldout_info",
    "plot_heldout",
    "plot_retrain",
    "retrain_info",
    "retrain_info_from_trials",
    "write_retrain_figure",
]


@dataclass(frozen=True, kw_only=True)
class HeldoutPoint:
    """One tested trial."""

    trial: int
    rank: int
    """1 = the study's best by tuning score."""
    tuning: float
    test: float
    test_std: float
    success_rate: float | None


@dataclass(frozen=True, kw_only=True)
class HeldoutInfo:
    """Everything the tuning-vs-test scatter shows."""

    points: tuple[HeldoutPoint, ...]
    best_on_test: int | None
    test_seeds: tuple[int, ...]
    title: str

    @property
    def mean_gap(self) -> float | None:
        """Mean of test − tuning (negative: the tuning scores were optimistic)."""
        gaps = [p.test - p.tuning for p in self.points]
        return sum(gaps) / len(gaps) if gaps else None


def heldout_info(summary: TestSummary, *, title: str | None = None) -> HeldoutInfo:
    """The scatter's numbers from :func:`autorl.study.summarize_tests`."""
    seeds = sorted({s for r in summary.rows for s in r.test_seeds})
    return HeldoutInfo(
        points=tuple(
            HeldoutPoint(
                trial=r.trial,
                rank=r.rank,
                tuning=r.tuning_value,
                test=r.test_reward_mean,
                test_std=r.test_reward_std,
                success_rate=r.test_success_rate,
            )
            for r in summary.rows
        ),
        best_on_test=summary.best_on_test,
        test_seeds=tuple(seeds),
        title=title or f"Tuning vs held-out test score, study {summary.study_name}",
    )


def _seed_text(seeds: Sequence[int]) -> str:
    if not seeds:
        return ""
    if list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))) and len(seeds) > 2:
        return f"{seeds[0]}…{seeds[-1]}"
    return ", ".join(map(str, seeds))


def plot_heldout(info: HeldoutInfo) -> Any:
    """Test against tuning score per trial (± test std), the y = x line, the best on test starred."""
    import plotly.graph_objects as go

    fig = go.Figure()
    pts = info.points
    values = [p.tuning for p in pts] + [p.test for p in pts]
    if values:
        lo, hi = min(values), max(values)
        pad = (hi - lo) * 0.05 or 1.0
        fig.add_trace(
            go.Scatter(
                x=[lo - pad, hi + pad],
                y=[lo - pad, hi + pad],
                mode="lines",
                line={"dash": "dot", "color": "#888"},
                name="test = tuning",
                hoverinfo="skip",
            )
        )
    fig.add_trace(
        go.Scatter(
            x=[p.tuning for p in pts],
            y=[p.test for p in pts],
            error_y={"type": "data", "array": [p.test_std for p in pts], "visible": True},
            mode="markers+text",
            text=[f"trial {p.trial}" for p in pts],
            textposition="top center",
            marker={"size": 10, "color": palette_color(0)},
            name="tested trials",
            customdata=[[p.rank, p.test_std, "–" if p.success_rate is None else f"{p.success_rate:.2f}"] for p in pts],
            hovertemplate=(
                "%{text} (rank %{customdata[0]})<br>tuning %{x:.3f}<br>test %{y:.3f} ± %{customdata[1]:.3f}"
                "<br>test success %{customdata[2]}<extra></extra>"
            ),
        )
    )
    best = [p for p in pts if p.trial == info.best_on_test]
    if best:
        fig.add_trace(
            go.Scatter(
                x=[best[0].tuning],
                y=[best[0].test],
                mode="markers",
                marker={"symbol": "star", "size": 18, "color": palette_color(1)},
                name=f"best on test seeds: trial {best[0].trial}",
                hoverinfo="skip",
            )
        )
    gap = info.mean_gap
    sub = f"test seeds {_seed_text(info.test_seeds)}" + ("" if gap is None else f"; mean test − tuning {gap:+.3f}")
    fig.update_layout(
        title={"text": escape_text(info.title) + f"<br><sup>{escape_text(sub)}</sup>"},
        xaxis_title="reward on the tuning seeds (the study's score)",
        yaxis_title="reward on the held-out test seeds",
    )
    return fig


@dataclass(frozen=True, kw_only=True)
class RetrainInterval:
    """One retrained trial."""

    trial: int
    train_seeds: tuple[int, ...]
    rewards: tuple[float, ...]
    """Mean test reward of each retraining."""
    mean: float
    ci_low: float | None
    ci_high: float | None
    study_value: float | None
    """The score the study reported (tuning seeds)."""
    study_test: float | None
    """The trial's own policy on the test seeds."""


@dataclass(frozen=True, kw_only=True)
class RetrainInfo:
    """Everything the retraining plot shows."""

    intervals: tuple[RetrainInterval, ...]
    title: str
    confidence: float = 0.95


def retrain_info(results: Sequence[RetrainResult], *, title: str | None = None) -> RetrainInfo:
    """From :func:`autorl.study.retrain_trial` results."""
    intervals = []
    for r in results:
        ci = r.ci
        intervals.append(
            RetrainInterval(
                trial=r.trial,
                train_seeds=tuple(x.train_seed for x in r.runs),
                rewards=tuple(r.rewards),
                mean=r.mean,
                ci_low=None if ci is None else ci[0],
                ci_high=None if ci is None else ci[1],
                study_value=r.study_value,
                study_test=r.study_test,
            )
        )
    name = results[0].study_name if results else ""
    return RetrainInfo(
        intervals=tuple(intervals),
        title=title or f"Retraining with fresh seeds, study {name}",
        confidence=results[0].confidence if results else 0.95,
    )


def _num(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def retrain_info_from_trials(
    trials: Sequence[FrozenTrial], *, title: str = "Retraining with fresh seeds"
) -> RetrainInfo:
    """From the ``retrain_*`` user attrs (trials without them are skipped)."""
    intervals = []
    for t in trials:
        a = t.user_attrs
        rewards = a.get("retrain_rewards")
        mean = _num(a.get("retrain_reward_mean"))
        if not isinstance(rewards, list) or mean is None:
            continue
        intervals.append(
            RetrainInterval(
                trial=t.number,
                train_seeds=tuple(int(s) for s in a.get("retrain_train_seeds") or ()),
                rewards=tuple(float(x) for x in rewards),
                mean=mean,
                ci_low=_num(a.get("retrain_ci_low")),
                ci_high=_num(a.get("retrain_ci_high")),
                study_value=_num(t.value),
                study_test=_num(a.get("test_reward_mean")),
            )
        )
    return RetrainInfo(intervals=tuple(intervals), title=title)


def plot_retrain(info: RetrainInfo) -> Any:
    """Per trial: each retraining's test reward, their mean ± t-interval, the study's scores."""
    import plotly.graph_objects as go

    fig = go.Figure()
    xs = [f"trial {i.trial}" for i in info.intervals]
    for k, (x, iv) in enumerate(zip(xs, info.intervals, strict=True)):
        fig.add_trace(
            go.Scatter(
                x=[x] * len(iv.rewards),
                y=list(iv.rewards),
                mode="markers",
                marker={"size": 7, "color": palette_color(0), "opacity": 0.6},
                name="test reward per training seed",
                legendgroup="seeds",
                showlegend=k == 0,
                customdata=list(iv.train_seeds) or None,
                hovertemplate=f"{x}<br>training seed %{{customdata}}<br>test %{{y:.3f}}<extra></extra>"
                if iv.train_seeds
                else f"{x}<br>test %{{y:.3f}}<extra></extra>",
            )
        )
    pct = round(info.confidence * 100)
    fig.add_trace(
        go.Scatter(
            x=xs,
            y=[i.mean for i in info.intervals],
            error_y={
                "type": "data",
                "symmetric": False,
                "array": [0.0 if i.ci_high is None else i.ci_high - i.mean for i in info.intervals],
                "arrayminus": [0.0 if i.ci_low is None else i.mean - i.ci_low for i in info.intervals],
                "visible": True,
            },
            mode="markers",
            marker={"size": 12, "symbol": "line-ew-open", "color": palette_color(0), "line": {"width": 3}},
            name=f"mean ± {pct}% t-interval",
            hovertemplate="%{x}<br>mean %{y:.3f}<extra></extra>",
        )
    )
    for values, name, symbol, color in (
        ([i.study_value for i in info.intervals], "study's score (tuning seeds)", "x", palette_color(1)),
        ([i.study_test for i in info.intervals], "study's policy on the test seeds", "diamond", palette_color(2)),
    ):
        if any(v is not None for v in values):
            fig.add_trace(
                go.Scatter(
                    x=xs,
                    y=values,
                    mode="markers",
                    marker={"size": 11, "symbol": symbol, "color": color},
                    name=name,
                    hovertemplate=f"%{{x}}<br>{name} %{{y:.3f}}<extra></extra>",
                )
            )
    fig.update_layout(
        title={"text": escape_text(info.title)},
        xaxis_title="retrained trial",
        yaxis_title="mean reward on the held-out test seeds",
    )
    return fig


def heldout_figures(study: optuna.Study) -> list[tuple[str, Any]]:
    """The held-out figures a study's trials have attrs for (none: ``[]``)."""
    from autorl.study import fresh_trials, summarize_tests

    out: list[tuple[str, Any]] = []
    summary = summarize_tests(study)
    if summary.rows:
        out.append(("Tuning vs held-out test score (top trials)", plot_heldout(heldout_info(summary))))
    retrain = retrain_info_from_trials(
        fresh_trials(study), title=f"Retraining with fresh seeds, study {study.study_name}"
    )
    if retrain.intervals:
        out.append(("Retraining intervals", plot_retrain(retrain)))
    return out


def write_retrain_figure(result: RetrainResult, path: str | os.PathLike[str]) -> Path:
    """The ``autorl retrain`` page (plotly.js inlined: opens offline), written atomically."""
    target = Path(path)
    info = retrain_info([result])
    heading = f"Trial {result.trial}: {len(result.runs)} retrainings on the test seeds"
    atomic_write_text(target, figures_to_html([(heading, plot_retrain(info))], title=info.title))
    return target
