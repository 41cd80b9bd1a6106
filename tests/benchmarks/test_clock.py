"""benchmarks/clock.py end to end at a tiny budget: both arms, the kernel beside them, the figures written."""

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


def _clock(tmp_path: Path, spec_data: Any, *extra: str) -> tuple[subprocess.CompletedProcess[str], Any]:
    """benchmarks/clock.py on the tiny spec (2 trials of 20 steps, batch 2): the process and its JSON."""
    spec = tmp_path / "tiny.yaml"
    spec.write_text(yaml.safe_dump(spec_data()))
    out = tmp_path / "clock.json"
    cmd = [
        sys.executable, str(ROOT / "benchmarks" / "clock.py"),
        "--spec", str(spec), "--trials", "2", "--policy-steps", "20", "--eval-every", "10", "--batch", "2",
        "--json", str(out), *extra,
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    return res, json.loads(out.read_text())


def test_clock_runs_both_arms_and_the_kernel(tmp_path: Path, spec_data: Any) -> None:
    res, doc = _clock(tmp_path, spec_data)
    assert [a["batch"] for a in doc["arms"]] == [2, 1]
    for arm in doc["arms"]:
        assert arm["complete"] + arm["pruned"] == 2 and arm["policy_steps"] == 40 and arm["wall_seconds"] > 0
        phases = arm["phases"]
        assert phases["cvae_training_summed"] > 0 and phases["policy_updates"] > 0
        assert phases["start_to_first_trial"] > 0 and phases["after_last_trial"] > 0
        assert phases["start_to_first_trial"] + phases["first_trial_to_last_end"] < arm["wall_seconds"]
    kernel = doc["kernel"]
    assert kernel["steps_ratio"] > 0
    assert 0 < kernel["batched_fraction_of_peak"] < 1 and 0 < kernel["sequential_fraction_of_peak"] < 1
    assert "end to end:" in res.stdout and "of the kernel's ratio" in res.stdout and "matmul peak" in res.stdout
    assert "| of which policy updates" in res.stdout


def test_a_warm_registry_leaves_the_timed_arms_nothing_to_train(tmp_path: Path, spec_data: Any) -> None:
    res, doc = _clock(tmp_path, spec_data, "--registry", "warm", "--no-kernel")
    assert doc["registry"] == "warm" and "kernel" not in doc
    assert "warm-up (untimed)" in res.stdout and "registry warm" in res.stdout
    for arm in doc["arms"]:
        assert arm["complete"] + arm["pruned"] == 2 and arm["policy_steps"] == 40
        assert arm["phases"]["cvae_training_summed"] == 0  # every latent space came from the warm-up
        assert arm["phases"]["policy_updates"] > 0
