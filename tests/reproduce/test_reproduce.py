"""The reproduction driver (autorl.reproduce._reproduce): resume, failures, and smoke runs end to end.

The fast test fakes the runs (no training); the ``slow`` tests run every Fetch task's five
configurations end to end at ``smoke`` scale through the CLI.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from autorl import reproduce as rp
from autorl.cli import app
from autorl.reproduce import CONFIGURATION_NAMES, RunResult, parse_reproduce_spec
from autorl.reproduce import _reproduce as driver
from tests.reproduce.reproduce_helpers import STUDIES, TASK_SPECS, fake_run, spec_body

runner = CliRunner()


def test_driver_resumes_and_only_runs_missing_jobs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from autorl.data import make_synthetic_dataset, save_dataset

    data = tmp_path / "d.h5"
    save_dataset(make_synthetic_dataset(task="FetchReachDense", n_episodes=12, seed=0), data)
    body = spec_body(
        distill={"k": 8},
        k_sweep=None,
        scales={
            "smoke": {
                "total_steps": 600,
                "window_scale": 0.004,
                "k_scale": 1.0,
                "dataset": {"collect": {"episodes": 12}, "path": str(data)},
            }
        },
    )
    spec = parse_reproduce_spec(body, base_dir=str(tmp_path))
    calls: list[tuple[str, int]] = []

    def fake_execute(job: Any) -> RunResult:
        calls.append((job.name, job.seed_index))
        run = fake_run(job.name, job.seed_index, (-5.0, -6.0), key=job.run_key)
        rp.write_run(job.out_dir, run)
        return run

    monkeypatch.setattr(driver, "_execute", fake_execute)
    first = rp.reproduce(spec, scale="smoke", train_seeds=2, out_root=tmp_path / "out")
    assert len(calls) == 10 and first.new_runs == 10 and first.complete
    assert (tmp_path / "out" / "FetchReachDense-smoke" / "results.json").is_file()
    calls.clear()
    (tmp_path / "out" / "FetchReachDense-smoke" / "runs" / "adaptive-6-10k-seed1.json").unlink()
    again = rp.reproduce(spec, scale="smoke", train_seeds=2, out_root=tmp_path / "out")
    assert calls == [("adaptive-6-10k", 1)]
    assert again.resumed_runs == 9 and again.new_runs == 1
    more = rp.reproduce(spec, scale="smoke", train_seeds=3, out_root=tmp_path / "out")
    assert more.resumed_runs == 10 and sorted({s for _, s in calls[1:]}) == [2]

    def failing(job: Any) -> RunResult:
        raise RuntimeError("boom")

    monkeypatch.setattr(driver, "_execute", failing)
    (tmp_path / "out" / "FetchReachDense-smoke" / "runs" / "fixed-seed0.json").unlink()
    partial = rp.reproduce(spec, scale="smoke", train_seeds=3, out_root=tmp_path / "out")
    assert partial.failed_runs == ("fixed-seed0: RuntimeError: boom",) and not partial.complete
    with pytest.raises(Exception, match="1 run"):
        partial.raise_for_failures()
    doc = json.loads((tmp_path / "out" / "FetchReachDense-smoke" / "results.json").read_text())
    assert doc["complete"] is False and doc["resume"]["failed"] == ["fixed-seed0: RuntimeError: boom"]


# -- end to end at smoke scale -------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("task", sorted(TASK_SPECS))
def test_smoke_reproduction_via_cli(task: str, tmp_path: Path) -> None:
    spec = STUDIES / TASK_SPECS[task]
    res = runner.invoke(app, ["reproduce", str(spec), "--scale", "smoke", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    out_dir = Path(out["out_dir"])
    assert out_dir == Path("dashboards/results") / f"{task}-smoke"
    doc = json.loads((out_dir / "results.json").read_text())
    assert doc["task"] == task and doc["scale"] == "smoke" and doc["train_seeds"] == 1 and doc["complete"]
    confs = {c["name"]: c for c in doc["configurations"]}
    assert list(confs) == list(CONFIGURATION_NAMES)
    for name, c in confs.items():
        assert isinstance(c["reward_mean"], float) and c["reward_mean"] <= 0.0  # dense Fetch rewards
        assert c["reward_std"] >= 0 and 0 <= c["success_rate"] <= 1
        assert len(c["ci95"]) == 2 and c["ci95"][0] <= c["reward_mean"] <= c["ci95"][1]
        assert c["cvae_steps"] >= 1 and c["cvae_seconds"] >= 0
        if name != "baseline":
            assert c["test"]["name"] == "mann_whitney_u" and 0 <= c["test"]["p_value"] <= 1
            assert c["final_recon_loss"] > 0
    assert confs["baseline"]["cvae_steps"] == confs["fixed"]["cvae_steps"] == 300
    assert confs["baseline"]["change_vs_baseline_pct"] == 0.0
    for name in CONFIGURATION_NAMES[2:]:
        assert confs[name]["cvae_steps"] <= 300 and confs[name]["window"] in (20, 40, 60)
        assert confs[name]["speedup_vs_conservative"] > 0
    assert doc["k_sweep"] is not None and [p["k"] for p in doc["k_sweep"]["points"]] == [10, 20, 40, 80, 100]
    for f in (
        "results.csv",
        "results.md",
        "figures.html",
        "figure2-reward.html",
        "figure3-cvae-loss.html",
        "figure4-plateau-checks.html",
        "figure5-k-sensitivity.html",
    ):
        assert (out_dir / f).is_file(), f
    assert len(list((out_dir / "runs").glob("*.json"))) == 5

    # a rerun resumes every finished run; a lost run file retrains its policy but reuses its CVAE
    (out_dir / "runs" / "adaptive-6-10k-seed0.json").unlink()
    res = runner.invoke(app, ["reproduce", str(spec), "--scale", "smoke", "--json"])
    assert res.exit_code == 0, res.output
    again = json.loads(res.stdout)
    assert again["resume"] == {"resumed_runs": 4, "new_runs": 1, "failed": []}
    rerun = {c["name"]: c for c in again["configurations"]}["adaptive-6-10k"]
    assert rerun["cvae_reused"] == [True]
    assert rerun["reward_mean"] == pytest.approx(confs["adaptive-6-10k"]["reward_mean"])  # deterministic on CPU
