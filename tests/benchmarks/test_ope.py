"""benchmarks/ope.py end to end at a tiny size: FQE and the env on the same trials, the DOPE table, a re-fit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def test_ope_benchmark_ranks_the_same_trials_by_fqe_and_by_env(tmp_path: Path, reach_h5: Path) -> None:
    spec = tmp_path / "tiny.yaml"
    spec.write_text(
        yaml.safe_dump(
            {
                "name": "tiny",
                "task": "FetchReachDense",
                "dataset": {"path": str(reach_h5)},
                "distill": {"k": 20},
                "latent": {"delta": 0.5, "window": 10, "patience": 1, "max_steps": 60, "hidden_units": [32, 32]},
                "policy": {
                    "actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True},
                    "batch_size": 32,
                    "actor_hidden_size": 32,
                    "critic_hidden_size": 32,
                },
                "budget": {"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "batch": 2},
                "sampler": {"name": "RandomSampler", "kwargs": {"seed": 0}},
            }
        )
    )
    out = tmp_path / "out"
    base = [sys.executable, str(ROOT / "benchmarks" / "ope.py"), "--spec", str(spec), "--out", str(out)]
    base += [
        "--work",
        str(tmp_path / "work"),
        "--trials",
        "4",
        "--fqe-steps",
        "30",
        "--test-seeds",
        "2",
        "--test-episodes",
        "1",
    ]
    res = subprocess.run(base, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    result = json.loads((out / "ope.json").read_text())
    assert result["n_trials"] == 4 and result["fqe"]["steps"] == 30
    for row in result["trials"]:
        assert {"fqe_value", "env_reward", "test_reward"} <= set(row)
    fqe = result["quality"]["fqe_value"]
    assert -1.0 <= fqe["spearman_rho"] <= 1.0 and fqe["regret_at_1"] >= 0.0 and fqe["n"] == 4
    assert "Spearman" in (out / "ope.md").read_text() and "benchmarks/ope.py" in (out / "COMMAND.txt").read_text()
    # re-fit FQE with other settings on the same kept policies: no new trial, a new row
    res = subprocess.run([*base, "--rescore", "40:0.0003:2"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    again = json.loads((out / "ope.json").read_text())
    assert again["n_trials"] == 4 and again["quality"]["fqe[40, 0.0003, 2]"]["n"] == 4
    assert [r["test_reward"] for r in again["trials"]] == [r["test_reward"] for r in result["trials"]]
