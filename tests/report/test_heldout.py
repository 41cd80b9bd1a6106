"""Held-out figures (autorl.report._heldout), offline HTML, PNG export, and the pages as a browser renders them.

The info builders are checked on their own numbers; every HTML page we write inlines plotly.js
once (no script from a CDN); headless Chromium with no network renders the plots of a study
report and of a paper figure file (skipped, with the reason, where no Chromium is installed).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pytest

from autorl.policy import EvaluationResult
from autorl.report import (
    figures_to_html,
    heldout_info,
    plot_heldout,
    plot_retrain,
    retrain_info,
    retrain_info_from_trials,
    write_pngs,
    write_retrain_figure,
)
from autorl.study import RetrainResult, RetrainRun, TestRow, TestSummary
from tests.reproduce.reproduce_helpers import fake_result


def _summary() -> TestSummary:
    rows = (
        TestRow(
            trial=4,
            rank=1,
            tuning_value=3.0,
            test_reward_mean=2.0,
            test_reward_std=0.5,
            test_success_rate=0.4,
            test_seeds=(100, 101, 102),
        ),
        TestRow(
            trial=1,
            rank=2,
            tuning_value=2.5,
            test_reward_mean=2.25,
            test_reward_std=0.25,
            test_success_rate=None,
            test_seeds=(100, 101, 102),
        ),
    )
    return TestSummary(study_name="<b>s</b>", rows=rows)


def _eval(mean: float) -> EvaluationResult:
    return EvaluationResult(
        task="FetchReachDense",
        seeds=(100, 101),
        episode_rewards=np.array([[mean - 1.0], [mean + 1.0]]),
        episode_lengths=np.array([[50], [50]]),
        episode_success=np.array([[False], [True]]),
    )


def _retrain() -> RetrainResult:
    runs = tuple(
        RetrainRun(train_seed=1000 + i, test=_eval(m), tuning=None, cvae_key="k" * 64, cvae_reused=True, seconds=1.0)
        for i, m in enumerate((1.0, 2.0, 3.0))
    )
    return RetrainResult(
        study_name="s",
        trial=4,
        study_value=3.0,
        study_test=2.0,
        cvae_key="k" * 64,
        runs=runs,
        test_seeds=(100, 101),
        n_episodes=1,
    )


def test_heldout_info_and_plot() -> None:
    info = heldout_info(_summary())
    assert [(p.trial, p.tuning, p.test) for p in info.points] == [(4, 3.0, 2.0), (1, 2.5, 2.25)]
    assert info.best_on_test == 1 and info.test_seeds == (100, 101, 102)
    assert info.mean_gap == pytest.approx((-1.0 - 0.25) / 2)
    fig = plot_heldout(info)
    names = [t.name for t in fig.data]
    assert names == ["test = tuning", "tested trials", "best on test seeds: trial 1"]
    assert list(fig.data[1].y) == [2.0, 2.25] and list(fig.data[1].error_y.array) == [0.5, 0.25]
    assert list(fig.data[2].x) == [2.5]
    assert "&lt;b&gt;s&lt;/b&gt;" in fig.layout.title.text and "100…102" in fig.layout.title.text  # escaped name
    assert len(plot_heldout(heldout_info(TestSummary(study_name="e", rows=()))).data) == 1  # empty: no crash


def test_retrain_info_from_results_and_from_trial_attrs() -> None:
    result = _retrain()
    info = retrain_info([result])
    (iv,) = info.intervals
    assert iv.rewards == (1.0, 2.0, 3.0) and iv.mean == pytest.approx(2.0) and iv.train_seeds == (1000, 1001, 1002)
    assert iv.ci_low is not None and iv.ci_high is not None
    assert iv.ci_low == pytest.approx(2.0 - 4.302653 * 1.0 / np.sqrt(3), rel=1e-5)  # t(0.975, 2) · s/√n
    attrs = {
        "retrain_rewards": [1.0, 2.0, 3.0],
        "retrain_reward_mean": 2.0,
        "retrain_ci_low": iv.ci_low,
        "retrain_ci_high": iv.ci_high,
        "retrain_train_seeds": [1000, 1001, 1002],
        "test_reward_mean": 2.0,
    }
    trials = [
        optuna.trial.create_trial(value=3.0, user_attrs=attrs),
        optuna.trial.create_trial(value=1.0, user_attrs={"test_reward_mean": 0.5}),  # not retrained: skipped
    ]
    from_attrs = retrain_info_from_trials(trials)
    assert from_attrs.intervals[0].rewards == iv.rewards and from_attrs.intervals[0].ci_high == iv.ci_high
    assert from_attrs.intervals[0].study_value == 3.0 and len(from_attrs.intervals) == 1
    fig = plot_retrain(info)
    names = [t.name for t in fig.data]
    assert names == [
        "test reward per training seed",
        "mean ± 95% t-interval",
        "study's score (tuning seeds)",
        "study's policy on the test seeds",
    ]
    bar = fig.data[1].error_y
    assert bar.array[0] == pytest.approx(iv.ci_high - 2.0) and bar.arrayminus[0] == pytest.approx(2.0 - iv.ci_low)
    one = RetrainResult(**{**_retrain().__dict__, "runs": _retrain().runs[:1], "study_test": None})
    solo = plot_retrain(retrain_info([one]))  # one seed: no interval, no test marker
    assert list(solo.data[1].error_y.array) == [0.0] and len(solo.data) == 3


def _offline(html: str) -> None:
    assert html.count("plotly.js v") == 1, "plotly.js must be inlined exactly once"
    assert 'src="https://' not in html and "src='https://" not in html


def test_every_page_inlines_plotly_once(tmp_path: Path) -> None:
    from autorl.report import write_paper_figures

    page = figures_to_html(
        [("a", plot_heldout(heldout_info(_summary()))), ("b", plot_retrain(retrain_info([_retrain()])))], title="t"
    )
    _offline(page)
    path = write_retrain_figure(_retrain(), tmp_path / "dash" / "retrain-s-4.html")
    _offline(path.read_text())
    paths = write_paper_figures(fake_result(tmp_path), png=False)
    for key in ("figure2", "figure3", "figure4", "figure5", "figures"):
        _offline(paths[key].read_text())  # the per-figure files too (they used to load plotly.js from a CDN)


def test_png_export_missing_kaleido_or_browser_is_one_notice(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import importlib.util

    from autorl.report import _png

    fig = plot_heldout(heldout_info(_summary()))
    seen: list[str] = []
    real = importlib.util.find_spec
    monkeypatch.setattr(_png.importlib.util, "find_spec", lambda name: None if name == "kaleido" else real(name))
    assert write_pngs({"a": (fig, tmp_path / "a.png")}, notice=seen.append) == {}
    assert seen == [
        'PNG figures skipped: kaleido is not installed (pip install "autorl[report]"; it needs Chrome or Chromium)'
    ]
    monkeypatch.undo()

    class NoBrowser:
        def write_image(self, *_a: Any, **_k: Any) -> None:
            raise RuntimeError("\n\nKaleido requires Google Chrome to be installed.\n\nEither download ...")

    class Broken:
        def write_image(self, *_a: Any, **_k: Any) -> None:
            raise ValueError("bad figure\nsecond line")

    if _png.png_unavailable() is not None:
        pytest.skip("kaleido is not installed (pip install kaleido): the browser branch is not reached")
    seen.clear()
    assert (
        write_pngs({"a": (NoBrowser(), tmp_path / "a.png"), "b": (fig, tmp_path / "b.png")}, notice=seen.append) == {}
    )
    assert seen == [
        "PNG figures skipped: kaleido found no Chrome or Chromium (apt-get install chromium, or set BROWSER_PATH)"
    ]
    seen.clear()
    write_pngs({"a": (Broken(), tmp_path / "a.png")}, notice=seen.append)
    assert seen == ["PNG figures skipped: ValueError: bad figure"]


def test_paper_figures_print_one_notice_without_png(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from autorl.report import _png, write_paper_figures

    monkeypatch.setattr(_png, "png_unavailable", lambda: "PNG figures skipped: test")
    paths = write_paper_figures(fake_result(tmp_path))
    assert not any(k.endswith("_png") for k in paths)
    assert capsys.readouterr().err == "PNG figures skipped: test\n"


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.mark.skipif(_chromium() is None, reason="no Chrome/Chromium on this machine (apt-get install chromium)")
def test_png_export_through_kaleido(tmp_path: Path) -> None:
    from autorl.report import _png

    if _png.png_unavailable() is not None:
        pytest.skip("kaleido is not installed (pip install 'autorl[report]')")
    seen: list[str] = []
    written = write_pngs(
        {"a": (plot_heldout(heldout_info(_summary())), tmp_path / "a.png")}, width=400, height=300, notice=seen.append
    )
    assert seen == [] and written == {"a": tmp_path / "a.png"}
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _rendered(chromium: str, page: Path, tmp_path: Path) -> str:
    """The DOM after headless Chromium ran the page's scripts, with no network at all."""
    env = {**os.environ, "HOME": str(tmp_path)}
    cmd = [
        chromium,
        "--headless",
        "--disable-gpu",
        "--no-sandbox",
        "--no-first-run",
        "--disable-extensions",
        "--disable-dev-shm-usage",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--proxy-server=127.0.0.1:9",  # any network request fails: only what the file holds can render
        "--proxy-bypass-list=<-loopback>",
        "--virtual-time-budget=15000",
        "--dump-dom",
        page.resolve().as_uri(),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


@pytest.mark.skipif(_chromium() is None, reason="no Chrome/Chromium on this machine (apt-get install chromium)")
def test_pages_render_their_plots_offline_in_headless_chromium(tmp_path: Path) -> None:
    chromium = _chromium()
    assert chromium is not None
    report = tmp_path / "report.html"
    report.write_text(
        figures_to_html(
            [
                ("held out", plot_heldout(heldout_info(_summary()))),
                ("retrain", plot_retrain(retrain_info([_retrain()]))),
            ],
            title="t",
        )
    )
    dom = _rendered(chromium, report, tmp_path)
    assert dom.count('class="plot-container plotly"') == 2  # plotly ran and drew both figures
    assert dom.count("js-plotly-plot") >= 2 and "scatterlayer" in dom
    from autorl.report import write_paper_figures

    figure2 = write_paper_figures(fake_result(tmp_path / "paper"), png=False)["figure2"]
    assert 'class="plot-container plotly"' in _rendered(chromium, figure2, tmp_path)
    cdn = tmp_path / "cdn.html"  # the control: a CDN page draws nothing without the network
    cdn.write_text(plot_heldout(heldout_info(_summary())).to_html(include_plotlyjs="cdn", full_html=True))
    assert 'class="plot-container plotly"' not in _rendered(chromium, cdn, tmp_path)


def test_study_report_includes_the_heldout_figures(tmp_path: Path) -> None:
    from autorl.report import write_study_report

    url = f"sqlite:///{tmp_path}/r.db"
    study = optuna.create_study(study_name="r", storage=url, direction="maximize")
    out = tmp_path / "plain.html"
    study.add_trial(optuna.trial.create_trial(value=1.0))
    write_study_report(study_name="r", storage=url, artifacts=tmp_path / "a", out=out)
    assert "Tuning vs held-out test score" not in out.read_text()  # no attrs, no figure
    attrs = {
        "test_reward_mean": 0.5,
        "test_reward_std": 0.1,
        "test_success_rate": 0.2,
        "test_seeds": [100],
        "retrain_rewards": [0.4, 0.6],
        "retrain_reward_mean": 0.5,
        "retrain_ci_low": -0.8,
        "retrain_ci_high": 1.8,
    }
    study.add_trial(optuna.trial.create_trial(value=2.0, user_attrs=attrs))
    write_study_report(study_name="r", storage=url, artifacts=tmp_path / "a", out=out)
    html = out.read_text()
    assert "<h2>Tuning vs held-out test score (top trials)</h2>" in html and "<h2>Retraining intervals</h2>" in html
    _offline(html)
