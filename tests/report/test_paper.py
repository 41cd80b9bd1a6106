"""The paper's figures (autorl.report._paper) of a fake reproduction: the info step, then the files."""

from __future__ import annotations

from pathlib import Path

import pytest

from autorl.reproduce import CONFIGURATION_NAMES
from tests.reproduce.reproduce_helpers import fake_result


def test_figure_infos(tmp_path: Path) -> None:
    from autorl.report import cvae_loss_info, plateau_info, reward_info

    result = fake_result(tmp_path, n_seeds=2)
    bars = reward_info(result).bars
    assert [b.name for b in bars] == list(CONFIGURATION_NAMES)
    assert bars[0].change_pct == pytest.approx(0.0) and bars[3].change_pct > 0
    assert len(bars[3].per_train_seed) == 2
    curves = cvae_loss_info(result).curves
    assert {c.name for c in curves} == set(CONFIGURATION_NAMES[1:])  # no baseline curve
    assert curves[0].steps == (10, 20, 30)
    p = plateau_info(result)
    assert p.names == CONFIGURATION_NAMES[2:]
    assert p.speedup == (pytest.approx(1.0), pytest.approx(2.0), pytest.approx(4.0))
    assert p.series[0].check_steps == (40, 60) and p.series[0].deltas == (0.5, 0.02)


def test_write_paper_figures(tmp_path: Path) -> None:
    from autorl.report import write_paper_figures

    result = fake_result(tmp_path)
    paths = write_paper_figures(result, png=False)
    for key in ("figure2", "figure3", "figure4", "figure5", "figures"):
        assert paths[key].is_file() and paths[key].stat().st_size > 1000
    assert "K sweep not available" in paths["figure5"].read_text()
