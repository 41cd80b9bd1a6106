"""benchmarks/seeds.py end to end at a tiny budget: three arms, each study's choice retrained, the table written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def _tiny(tmp_path: Path, spec_data: Any) -> Path:
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump(spec_data(budget={"policy_steps": 20, "eval_every": 10, "eval_seeds": 1,
                                                     "eval_episodes": 2, "n_trials": 3})))  # fmt: skip
    return spec


def test_seeds_runs_three_arms_and_retrains_each_choice(tmp_path: Path, spec_data: Any) -> None:
    out = tmp_path / "out"
    cmd = [
        sys.executable, str(ROOT / "benchmarks" / "seeds.py"), "--spec", str(_tiny(tmp_path, spec_data)),
        "--sampler-seeds", "0", "1", "--wall", "1", "--batch", "2", "--seeds-per-trial", "2", "--eval-factor", "2",
        "--retrain-seeds", "2", "--lanes", "2", "--out", str(out),
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads((out / "results.json").read_text())
    assert doc["arms"] == ["S1", "S2", "S1-eval2x"]
    assert sorted((r["arm"], r["sampler_seed"]) for r in doc["rows"]) == sorted(
        (a, s) for a in doc["arms"] for s in (0, 1)
    )
    for row in doc["rows"]:
        assert row["complete"] >= 1 and len(row["retrain_rewards"]) == 2
        assert row["gap"] == pytest.approx(row["retrain_mean"] - row["tuning_value"])
        if row["arm"] == "S2":
            assert len(row["best_seed_values"]) == 2  # the chosen trial had two training seeds
    by = {s["arm"]: s for s in doc["summary"]}
    assert by["S1"]["n"] == 2 and "vs_S1_detectable" in by["S2"] and "vs_S1_welch_p" in by["S1-eval2x"]
    for name in ("table.md", "figure.html", "COMMAND.txt"):
        assert (out / name).stat().st_size > 0
    assert "| S2 | 2 |" in (out / "table.md").read_text()


def test_seeds_cost_runs_the_same_trials_at_one_and_s_seeds(tmp_path: Path, spec_data: Any) -> None:
    out = tmp_path / "out"
    cmd = [
        sys.executable, str(ROOT / "benchmarks" / "seeds.py"), "--spec", str(_tiny(tmp_path, spec_data)),
        "--cost", "2", "--batch", "2", "--seeds-per-trial", "2", "--out", str(out),
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads((out / "cost.json").read_text())
    one, two = doc["rows"]
    assert (one["seeds_per_trial"], two["seeds_per_trial"]) == (1, 2)
    assert one["trials"] == two["trials"] == 2 and one["complete"] == two["complete"] == 2
    assert two["member_policy_steps"] == 2 * one["member_policy_steps"] == 80
    assert doc["ratio"] > 0 and "costs" in res.stdout
