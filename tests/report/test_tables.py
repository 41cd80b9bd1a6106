"""The results files of a fake reproduction: results.json and its tables (autorl.report._tables)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import autorl.stats as rp_stats
from autorl import reproduce as rp
from autorl.report import results_markdown, write_results_tables
from autorl.reproduce import CONFIGURATION_NAMES, write_results_json
from tests.reproduce.reproduce_helpers import fake_result


def test_results_files(tmp_path: Path) -> None:
    result = fake_result(tmp_path, n_seeds=2)
    paths = {"json": write_results_json(result), **write_results_tables(result)}
    doc = json.loads(paths["json"].read_text())
    assert doc["task"] == "FetchReachDense" and doc["scale"] == "smoke" and doc["train_seeds"] == 2
    assert doc["complete"] is True
    names = [c["name"] for c in doc["configurations"]]
    assert names == list(CONFIGURATION_NAMES)
    for c in doc["configurations"]:
        for key in (
            "reward_mean",
            "reward_std",
            "change_vs_baseline_pct",
            "std_change_vs_baseline_pct",
            "success_rate",
            "cvae_steps",
            "cvae_seconds",
            "final_recon_loss",
            "iqm",
            "ci95",
            "test",
            "window",
            "window_paper",
        ):
            assert key in c, key
        assert len(c["ci95"]) == 2
    adaptive = doc["configurations"][3]
    assert adaptive["window"] == 40 and adaptive["window_paper"] == 10_000
    assert doc["configurations"][0]["final_recon_loss"] is None  # NaN never reaches JSON
    assert doc["cvae_artifacts"] == {"trained": 8, "reused": 0, "note": doc["cvae_artifacts"]["note"]}
    cor = doc["correlations"]
    assert cor["n_runs"] == 8 and cor["recon_vs_reward"] is None  # every fake run has the same loss
    assert cor["cvae_steps_vs_reward"]["rho"] == pytest.approx(
        rp.run_correlations(result.runs)["cvae_steps_vs_reward"]["rho"]
    )
    assert doc["compute"]["cvae_seconds"] == pytest.approx(sum(r.cvae_seconds for r in result.runs))
    csv_lines = paths["csv"].read_text().splitlines()
    assert csv_lines[0].startswith("name,label,reward_mean") and len(csv_lines) == 6
    md = paths["markdown"].read_text()
    assert md == results_markdown(doc)
    assert "| adaptive-6-10k | 40 |" in md and "Welch" in md and "Command: `autorl reproduce" in md
    # power: Welch's detectable difference at N = 2 per arm, from the two arms' spreads of seed means
    fixed = doc["configurations"][1]
    base = doc["configurations"][0]
    expected = rp_stats.welch_detectable_difference(
        float(np.std(fixed["per_train_seed"], ddof=1)), float(np.std(base["per_train_seed"], ddof=1)), 2, 2
    )
    assert fixed["test"]["detectable_difference"] == pytest.approx(expected)
    assert fixed["test"]["detectable_difference_pct"] == pytest.approx(100 * expected / abs(base["reward_mean"]))
    assert "detectable Δ (80% power)" in md and f"{expected:.3f}" in md
    assert "detectable_difference" in csv_lines[0]
    # what the next budget is planned from: per-run wall time by stage
    assert "| configuration | CVAE s | policy s | eval s | run s |" in md
    assert "| fixed | 3 | 4 | 0.5 | 7 |" in md  # seeds 0/1: policy 3 / 4 s, CVAE 3 s, run 6.5 / 7.5 s
    assert "Stages: D_full 2 s (collected); distillation 0.5 s (computed)" in md
    assert fixed["wall_seconds"] == pytest.approx(np.mean([r.wall_seconds for r in result.runs if r.name == "fixed"]))
    assert not list(result.out_dir.glob(".*.tmp"))
