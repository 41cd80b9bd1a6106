"""benchmarks/search.py end to end at a tiny budget: both arms run, the replay tests, the outputs are written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def test_search_benchmark_runs_both_arms_and_writes_the_table(tmp_path: Path, reach_h5: Path) -> None:
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "search.py"),
        "--data", str(reach_h5),
        "--budget-minutes", "0.4",
        "--seeds", "0",
        "--lanes", "1",
        "--policy-steps", "40",
        "--eval-every", "20",
        "--eval-seeds", "1",
        "--eval-episodes", "2",
        "--test-seeds", "2",
        "--test-episodes", "1",
        "--startup", "2",
        "--batch", "4",
        "--k", "10",
        "--window", "20",
        "--cvae-max-steps", "100",
        "--work", str(tmp_path / "work"),
        "--out", str(out),
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    data = json.loads((out / "search.json").read_text())
    runs = {r["arm"]: r for r in data["runs"]}
    assert set(runs) == {"autorl", "coupled"}
    for arm, r in runs.items():
        assert r["trials_finished"] >= 1, arm
        assert r["curve"], arm  # at least one best trial, tested on the held-out seeds
        times = [p["seconds"] for p in r["curve"]]
        assert times == sorted(times) and times[-1] <= 0.4 * 60
        assert all(p["tuning_value"] < q["tuning_value"] for p, q in zip(r["curve"], r["curve"][1:], strict=False))
    assert runs["coupled"]["cvae_trainings"] == runs["coupled"]["trials_finished"]  # stock PLAS: one CVAE per trial
    assert runs["autorl"]["cvae_trainings"] <= 2  # the registry: once per latent key
    per_seed = data["summary"]["per_seed"][0]
    assert per_seed["target"] == runs["coupled"]["final_test_reward"]
    assert per_seed["coupled_time_to_target"] is not None
    md = (out / "search.md").read_text()
    assert "Speed-up in time to the coupled arm's final best" in md and "python benchmarks/search.py" in md
    assert (out / "search.html").exists() and (out / "COMMAND.txt").exists()
