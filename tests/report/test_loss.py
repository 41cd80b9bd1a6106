"""One loss-curve plot (autorl.report._loss): the study report's CVAE curves and the paper's Figure 3."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import autorl.report._paper as paper
import autorl.report._study as study_report
from autorl.latent import CVAEArchitecture, CVAEArtifact
from autorl.report import (
    LossCurvesInfo,
    cvae_loss_info,
    loss_curves_info,
    paper_figures,
    plot_loss_curves,
    write_study_report,
)
from autorl.report._loss import palette_color


def _artifact(key: str, steps: int, every: int = 3, stop_reason: str = "plateau") -> CVAEArtifact:
    n = -(-steps // every)
    recon = [float(x) for x in np.exp(-np.arange(n) / 50.0) + 0.01]
    arch = CVAEArchitecture(observation_size=3, action_size=2, latent_size=4)
    metadata = {
        "steps": steps,
        "stop_reason": stop_reason,
        "loss_history": {"every": every, "recon": recon, "kl": [0.1] * n},
    }
    return CVAEArtifact(key=key, architecture=arch, encoder_state={}, decoder_state={}, metadata=metadata)


class _Plan:
    task = "FetchReachDense-v4"
    scale = "smoke"
    total_steps = 600
    policy_steps = 300
    evaluation: dict[str, Any] = {"n_seeds": 2, "n_episodes": 2}  # noqa: RUF012

    def configuration(self, name: str) -> Any:
        return SimpleNamespace(
            label={"fixed": "Decoupled (Fixed)", "adaptive-3-5k": "Adaptive (3%, 5k)"}.get(name, name)
        )


def _run(name: str, seed_index: int, art: CVAEArtifact | None) -> Any:
    """A run as a reproduction records it: the artifact's curve downsampled into the run file."""
    return SimpleNamespace(
        name=name,
        seed_index=seed_index,
        cvae_key=None if art is None else art.key,
        cvae_steps=300 if art is None else art.steps,
        cvae_stop_reason="coupled" if art is None else art.stop_reason,
        loss_curve={} if art is None else art.loss_curve(400).to_dict(),
    )


def _result(arts: dict[tuple[str, int], CVAEArtifact]) -> Any:
    runs = [_run("baseline", 0, None)] + [_run(n, s, a) for (n, s), a in arts.items()]
    configurations = [
        SimpleNamespace(name="baseline", final_recon_loss=None),
        SimpleNamespace(name="fixed", final_recon_loss=0.0123),
        SimpleNamespace(name="adaptive-3-5k", final_recon_loss=None),
    ]
    return SimpleNamespace(
        plan=_Plan(), runs=runs, configurations=configurations, train_seeds=2, k_sweep=None, k_sweep_error="off"
    )


def _lines(fig: Any) -> list[Any]:
    return [t for t in fig.data if t.mode == "lines"]


def test_study_curves() -> None:
    arts = {"aaaaaaaaaa": _artifact("a" * 64, steps=1000), "bbbbbbbbbb": _artifact("b" * 64, 50, 1, "fixed")}
    info = loss_curves_info(arts)
    assert isinstance(info, LossCurvesInfo) and not info.stop_marks
    a, b = info.curves
    assert a.steps == arts["aaaaaaaaaa"].loss_curve().steps and a.steps[-1] == 1000  # partial last block at its end
    assert a.steps[:3] == (3, 6, 9) and b.steps == tuple(range(1, 51))
    fig = plot_loss_curves(info)
    assert [t.name for t in fig.data] == ["aaaaaaaaaa (plateau)", "bbbbbbbbbb (fixed)"]
    assert list(fig.data[0].x) == list(a.steps) and list(fig.data[0].y) == list(a.recon)
    assert [t.line.color for t in fig.data] == [palette_color(0), palette_color(1)]
    assert fig.layout.yaxis.type == "log" and fig.layout.xaxis.title.text == "CVAE gradient step"
    assert len(loss_curves_info(arts, max_points=10).curves[0].steps) <= 10


def test_figure3_lines_per_seed_colours_and_stop_marks() -> None:
    arts = {
        ("fixed", 0): _artifact("c" * 64, 300, 1, "fixed"),
        ("fixed", 1): _artifact("d" * 64, 300, 1, "fixed"),
        ("adaptive-3-5k", 0): _artifact("e" * 64, 4_001, 2),
    }
    info = cvae_loss_info(_result(arts))
    assert isinstance(info, LossCurvesInfo) and info.stop_marks and info.log_y
    assert [(c.name, c.seed_index) for c in info.curves] == list(arts)  # no baseline line
    adaptive = info.curves[2]
    assert len(adaptive.steps) <= 400 and adaptive.steps[-1] == adaptive.stop_step == 4_001
    fig = plot_loss_curves(info)
    lines = _lines(fig)
    assert [t.name for t in lines] == ["Decoupled (Fixed) (final 0.0123)"] * 2 + ["Adaptive (3%, 5k)"]
    assert [t.showlegend for t in lines] == [True, False, True]  # one legend entry per configuration
    # the configuration colours of Figures 2 and 4 (the baseline keeps colour 0)
    assert [t.line.color for t in lines] == [palette_color(1), palette_color(1), palette_color(2)]
    marks = [t for t in fig.data if t.mode == "markers"]
    assert [list(t.x) for t in marks] == [[300], [300], [4_001]]
    assert [t.y[0] for t in marks] == [c.recon[-1] for c in info.curves]
    assert "Figure 3" in fig.layout.title.text and "coupled baseline is not drawn" in fig.layout.title.text


def test_both_figures_put_an_artifact_at_the_same_steps() -> None:
    art = _artifact("f" * 64, 12_345, every=7)
    study_fig = plot_loss_curves(loss_curves_info({"ffffffffff": art}, max_points=400))
    paper_fig = plot_loss_curves(cvae_loss_info(_result({("fixed", 0): art})))
    (s,), (p,) = _lines(study_fig), _lines(paper_fig)
    assert list(s.x) == list(p.x) and list(s.y) == list(p.y)
    assert s.x[-1] == 12_345


def test_paper_figures_draw_figure3_with_the_one_plot(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[LossCurvesInfo] = []

    def spy(info: LossCurvesInfo) -> Any:
        calls.append(info)
        return plot_loss_curves(info)

    monkeypatch.setattr(paper, "plot_loss_curves", spy)
    for name in ("reward_info", "plateau_info", "plot_rewards", "plot_plateau"):
        monkeypatch.setattr(paper, name, lambda *_: None)
    figures = paper_figures(_result({("fixed", 0): _artifact("c" * 64, 300, 1, "fixed")}))
    assert len(calls) == 1 and calls[0].title.startswith("Figure 3")
    assert [t.name for t in _lines(figures["figure3"])] == ["Decoupled (Fixed) (final 0.0123)"]


def test_study_report_draws_curves_with_the_one_plot(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import optuna

    from autorl.errors import AutorlError

    url = f"sqlite:///{tmp_path / 's.db'}"
    optuna.create_study(study_name="s", storage=url).optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)
    arts = {"a" * 64: _artifact("a" * 64, 100), "b" * 64: _artifact("b" * 64, 40, 1, "fixed")}
    rows = [
        SimpleNamespace(
            trial_number=i,
            actual_seconds=1.0,
            coupled_equivalent_seconds=2.0,
            cvae_seconds_saved=0.5,
            cvae_reused=bool(i),
            cvae_key=key,
        )
        for i, key in enumerate([*arts, "c" * 64])
    ]

    class _Registry:
        def __init__(self, **_: Any) -> None:
            pass

        def __enter__(self) -> _Registry:
            return self

        def __exit__(self, *_: Any) -> None:
            pass

        def load(self, key: str) -> CVAEArtifact:
            if key not in arts:
                raise AutorlError(f"no CVAE with key {key}")
            return arts[key]

    calls: list[LossCurvesInfo] = []

    def spy(info: LossCurvesInfo) -> Any:
        calls.append(info)
        return plot_loss_curves(info)

    monkeypatch.setattr(study_report, "compute_report", lambda *_: SimpleNamespace(trials=rows))
    monkeypatch.setattr(study_report, "CVAERegistry", _Registry)
    monkeypatch.setattr(study_report, "plot_loss_curves", spy)
    path = write_study_report(study_name="s", storage=url, artifacts=tmp_path / "art", out=tmp_path / "r.html")
    assert path.is_file() and "CVAE loss curves" in path.read_text()
    (info,) = calls
    assert [c.name for c in info.curves] == ["aaaaaaaaaa", "bbbbbbbbbb"]  # the missing one is skipped
    assert info.curves[0].steps[-1] == 100 and info.curves[1].steps == tuple(range(1, 41))
