"""User strings in reports are text, never markup: study names, labels, task names, notes.

A study called ``<script>alert(1)</script>`` must show as that text: HTML-escaped in our own
page wrapper, HTML-escaped where it goes into plotly text (plotly renders a subset of HTML in
titles, legends, ticks, hover labels and tables, and turns ``&lt;`` back into ``<`` when it draws).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

import autorl.report._k_sensitivity as k_report
import autorl.report._study as study_report
from autorl.report import (
    KSensitivityInfo,
    KSensitivitySeries,
    LossCurvesInfo,
    PlateauInfo,
    PlateauSeries,
    RewardBar,
    RewardInfo,
    figures_to_html,
    loss_curves_info,
    paper_figures,
    plot_k_sensitivity,
    plot_loss_curves,
    plot_plateau,
    plot_results_table,
    plot_rewards,
    write_paper_figures,
    write_study_report,
)
from tests.report.test_loss import _artifact
from tests.reproduce.reproduce_helpers import fake_result

EVIL = "<script>alert(1)</script>"
SAFE = "&lt;script&gt;alert(1)&lt;/script&gt;"
IMG = "<img src=x onerror=alert(2)>"


def _texts(fig: Any) -> str:
    """Every string in the figure that plotly may draw (all but ``legendgroup``, an identifier)."""
    out: list[str] = []

    def walk(obj: Any) -> None:
        if isinstance(obj, dict):
            for key, value in obj.items():
                if key != "legendgroup":
                    walk(value)
        elif isinstance(obj, (list, tuple)):
            for value in obj:
                walk(value)
        elif isinstance(obj, str):
            out.append(obj)

    walk(fig.to_plotly_json())
    return "\n".join(out)


def test_figures_to_html_escapes_the_title_and_headings() -> None:
    import plotly.graph_objects as go

    page = figures_to_html([(IMG, go.Figure())], title=f"autorl study {EVIL}")
    assert EVIL not in page and IMG not in page
    assert f"<title>autorl study {SAFE}</title>" in page and f"<h1>autorl study {SAFE}</h1>" in page
    assert "<h2>&lt;img src=x onerror=alert(2)&gt;</h2>" in page


def test_a_study_named_like_a_script_is_text_in_its_report(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import optuna

    url = f"sqlite:///{tmp_path / 's.db'}"
    optuna.create_study(study_name=EVIL, storage=url).optimize(
        lambda t: t.suggest_categorical("x", [IMG, "plain"]) == "plain", n_trials=3
    )
    art = _artifact("a" * 64, 50, 1, stop_reason=EVIL)
    rows = [
        SimpleNamespace(
            trial_number=0,
            actual_seconds=1.0,
            coupled_equivalent_seconds=2.0,
            cvae_seconds_saved=0.5,
            cvae_reused=False,
            cvae_key="a" * 64,
        )
    ]

    class _Registry:
        def __init__(self, **_: Any) -> None:
            pass

        def __enter__(self) -> _Registry:
            return self

        def __exit__(self, *_: Any) -> None:
            pass

        def load(self, key: str) -> Any:
            return art

    monkeypatch.setattr(study_report, "compute_report", lambda *_: SimpleNamespace(trials=rows))
    monkeypatch.setattr(study_report, "CVAERegistry", _Registry)
    path = write_study_report(study_name=EVIL, storage=url, artifacts=tmp_path / "art", out=tmp_path / "r.html")
    page = path.read_text()
    assert f"<h1>autorl study {SAFE}</h1>" in page
    # neither our wrapper nor any figure (optuna's hover text holds the params) carries live markup
    assert "<script>alert(" not in page and "<img src=x" not in page


def test_loss_curve_labels_titles_and_stop_reasons_are_escaped() -> None:
    info = loss_curves_info({EVIL: _artifact("b" * 64, 30, 1, stop_reason=IMG)}, title=f"curves of {EVIL}")
    info = dataclasses.replace(info, subtitle=IMG, stop_marks=True)
    fig = plot_loss_curves(info)
    assert fig.data[0].name == f"{SAFE} (&lt;img src=x onerror=alert(2)&gt;)"
    assert fig.layout.title.text.startswith(f"curves of {SAFE}<br><sup>&lt;img")
    assert EVIL not in _texts(fig) and IMG not in _texts(fig)
    assert "<br>" in fig.data[0].hovertemplate  # our own markup stays


def test_paper_figures_escape_labels_test_names_and_notes() -> None:
    bar = RewardBar(
        name="fixed",
        label=EVIL,
        mean=1.0,
        std=0.1,
        ci95=(0.9, 1.1),
        per_train_seed=(1.0, 1.0),
        change_pct=1.0,
        std_change_pct=0.0,
        p_value=0.5,
        test=IMG,
    )
    rewards = plot_rewards(RewardInfo(bars=(bar,), train_seeds=2, title=EVIL, subtitle=IMG, y_title=EVIL))
    assert list(rewards.data[0].x) == [SAFE] and list(rewards.data[1].x) == [SAFE, SAFE]
    assert EVIL not in _texts(rewards) and IMG not in _texts(rewards)

    series = PlateauSeries(
        name="adaptive",
        label=EVIL,
        seed_index=0,
        delta_threshold=0.1,
        window=10,
        check_steps=(20, 30),
        deltas=(0.5, 0.01),
        counters=(0, 1),
        stop_step=30,
        stop_reason=IMG,
    )
    plateau = plot_plateau(
        PlateauInfo(
            series=(series,),
            names=("adaptive",),
            labels=(EVIL,),
            mean_steps=(30.0,),
            steps_per_seed=((30,),),
            speedup=(1.0,),
            conservative=IMG,
            title=EVIL,
            subtitle=EVIL,
        )
    )
    assert plateau.data[0].name == SAFE
    assert EVIL not in _texts(plateau) and IMG not in _texts(plateau)


def test_the_k_sensitivity_figure_escapes_dataset_names(monkeypatch: pytest.MonkeyPatch) -> None:
    info = KSensitivityInfo(
        series=(
            KSensitivitySeries(
                name=EVIL, ks=(4, 8), spread=(1.0, 2.0), density=(2.0, 1.0), pareto=(True, True), front_ks=(4, 8)
            ),
        ),
        x_title="spread",
        y_title="density",
        title=IMG,
    )
    monkeypatch.setattr(k_report, "k_sensitivity_info", lambda _: info)
    fig = plot_k_sensitivity(None)  # type: ignore[arg-type]
    assert [t.name for t in fig.data] == [SAFE, f"{SAFE} Pareto front"]
    assert EVIL not in _texts(fig) and IMG not in _texts(fig)


def test_reproduction_pages_escape_configuration_labels_and_notes(tmp_path: Path) -> None:
    result = fake_result(tmp_path, n_seeds=2)
    plan = result.plan
    evil_confs = tuple(dataclasses.replace(c, label=f"{c.label} {EVIL}") for c in plan.configurations)
    result = dataclasses.replace(
        result, plan=dataclasses.replace(plan, configurations=evil_confs), k_sweep=None, k_sweep_error=IMG
    )
    table = plot_results_table(result)
    assert all(SAFE in cell for cell in table.data[0].cells.values[0])
    for key, fig in paper_figures(result).items():
        assert EVIL not in _texts(fig) and IMG not in _texts(fig), key
    assert paper_figures(result)["figure5"].layout.annotations[0].text.endswith("&lt;img src=x onerror=alert(2)&gt;")
    paths = write_paper_figures(result, png=False)
    for key in ("figure2", "figure3", "figure4", "figure5", "figures"):
        page = paths[key].read_text()
        assert EVIL not in page and IMG not in page, key


def test_loss_curves_info_is_unchanged_only_the_plot_escapes() -> None:
    """The info step keeps the raw strings (data); escaping belongs to the drawing step."""
    info: LossCurvesInfo = loss_curves_info({EVIL: _artifact("c" * 64, 10, 1)})
    assert info.curves[0].label == EVIL
