"""benchmarks/search.py: the metrics on constructed curves (exact arithmetic), then end to end at a tiny budget."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
import search  # noqa: E402


def _run(arm: str, seed: int, points: list[tuple[float, float]], first: float = 5.0) -> dict[str, Any]:
    curve = [{"seconds": t, "test_reward": v, "policy_steps": 100 * i} for i, (t, v) in enumerate(points, 1)]
    return {
        "arm": arm,
        "seed": seed,
        "curve": curve,
        "final_test_reward": points[-1][1] if points else None,
        "final_test_success": 0.0,
        "first_finished_seconds": first,
        "trials_finished": len(points),
        "trials_pruned": 0,
        "policy_steps_total": 100 * len(points),
        "cvae_trainings": 1,
        "cvae_seconds_total": 10.0,
    }


def test_time_to_target_and_speed_ups_on_constructed_curves() -> None:
    """random 0, the best arm's median final 100: targets 50/75/90; autorl reaches 90 at 20 s and 40 s,
    coupled-tuned at 80 s and never (> B = 100 s); the speed-ups are 4× and a lower bound 2.5×."""
    assert search.time_to([{"seconds": 3.0, "test_reward": 1.0}], 1.0) == 3.0
    assert search.time_to([{"seconds": 3.0, "test_reward": 0.9}], 1.0) is None
    assert search.best_at([{"seconds": 3.0, "test_reward": 1.0}, {"seconds": 9.0, "test_reward": 2.0}], 5.0) == 1.0
    assert search.best_at([{"seconds": 3.0, "test_reward": 1.0}], 2.0) is None
    runs = [
        _run("autorl", 0, [(10, 60), (20, 95), (50, 100)]),
        _run("autorl", 1, [(10, 40), (40, 92), (90, 100)]),
        _run("coupled-tuned", 0, [(30, 50), (80, 90)]),
        _run("coupled-tuned", 1, [(30, 55), (60, 80)]),
        _run("autorl-no-reuse", 0, [(40, 95)]),
        _run("autorl-no-reuse", 1, [(70, 91)]),
    ]
    s = search.summarize(runs, random=0.0, budget=100.0)
    assert (s["reference"], s["reference_arm"]) == (100.0, "autorl")  # medians: 100, 85, 93
    assert s["targets"] == pytest.approx({"50%": 50.0, "75%": 75.0, "90%": 90.0})
    au, ct = s["arms"]["autorl"]["time_to_target"], s["arms"]["coupled-tuned"]["time_to_target"]
    assert au["90%"]["times"] == [20.0, 40.0] and au["90%"]["median"] == 30.0
    assert ct["90%"]["times"] == [80.0, None] and ct["90%"]["reached"] == "1/2" and ct["90%"]["median"] is None
    sp = s["speedup_autorl_vs_coupled_tuned"]["90%"]
    assert sp["ratios"] == pytest.approx([4.0, 2.5]) and sp["bound"] == "lower"
    assert sp["geomean"] == pytest.approx(math.sqrt(10.0))
    assert s["speedup_autorl_vs_coupled_tuned"]["50%"]["ratios"] == pytest.approx([3.0, 0.75])  # 30/10, 30/40
    half = next(b for b in s["speedup_by_budget"] if b["fraction"] == 0.5)
    assert [p["coupled_tuned_best"] for p in half["per_seed"]] == [50.0, 55.0]  # the best by 50 s
    assert half["ratios"] == pytest.approx([5.0, 50 / 40])  # autorl reached 50 at 10 s and 55 at 40 s
    assert s["arms"]["coupled-tuned"]["regret"]["mean"] == pytest.approx((10 + 20) / 2)
    lever = next(lv for lv in s["levers"] if lv["arm"] == "autorl-no-reuse")
    assert lever["quality"]["mean"] == pytest.approx((5 + 9) / 2)
    assert lever["speedup_90"]["ratios"] == pytest.approx([2.0, 70 / 40]) and lever["speedup_90"]["bound"] is None
    # a seed where neither side reached the target has no ratio; only the fast side missing: an upper bound
    both = search.paired_speedup({0: None, 1: None}, {0: None, 1: 50.0}, 100.0)
    assert both["ratios"] == [0.5] and both["bound"] == "upper" and both["neither_reached"] == 1


def _base(tmp_path: Path, spec_data: Any) -> Path:
    data = spec_data(budget={"policy_steps": 40, "eval_every": 20, "eval_seeds": 1, "eval_episodes": 2, "batch": 4})
    data["evaluation"] = {"test_seeds": [100, 101], "test_episodes": 1}
    data["latent"] = {"delta": 0.05, "window": 20, "patience": 1, "max_steps": 100, "hidden_units": [32, 32]}
    data["policy"] = {"actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True}}
    for k in ("actor_hidden_size", "critic_hidden_size", "batch_size"):
        data["policy"][k] = 32
    path = tmp_path / "base.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_headline_arms_of_a_seed_run_first_and_side_by_side() -> None:
    """On two lanes, jobs start in pairs: autorl and coupled-tuned of one seed are a pair, every seed
    first; the other arms follow on the first --ablation-seeds seeds."""
    from argparse import Namespace

    a = Namespace(seeds=[0, 1, 2], arms=list(search.ARMS), ablation_seeds=1)
    jobs = search.jobs_of(a)
    assert jobs[:6] == [(arm, s) for s in (0, 1, 2) for arm in ("autorl", "coupled-tuned")]
    assert jobs[6:] == [(arm, 0) for arm in search.ARMS if arm not in search.HEADLINE]


def test_a_resumed_experiment_stays_on_the_cpu_type_of_its_recorded_runs(tmp_path: Path) -> None:
    """A task's arms all run on one CPU type: adding runs on another is refused in one line naming
    the ledger and both CPUs; runs of this CPU (or none yet) pass."""
    ledger = tmp_path / "runs.jsonl"
    here = "AMD EPYC; flags: avx2 avx512f avx512_bf16"
    search.check_one_cpu_type([], here, ledger)
    search.check_one_cpu_type([{"cpu": here}, {"cpu": None}], here, ledger)
    with pytest.raises(
        SystemExit,
        match=r"runs\.jsonl: its runs ran on AMD EPYC; flags: avx2, this machine is .*avx512_bf16.*--mixed-cpu",
    ):
        search.check_one_cpu_type([{"cpu": "AMD EPYC; flags: avx2"}, {"cpu": here}], here, ledger)


@pytest.mark.slow
def test_search_benchmark_runs_the_arms_resumably_and_writes_the_table(tmp_path: Path, spec_data: Any) -> None:
    out = tmp_path / "out"
    cmd = [
        sys.executable, str(ROOT / "benchmarks" / "search.py"), "--spec", str(_base(tmp_path, spec_data)),
        "--arms", "coupled", "coupled-tuned", "autorl", "autorl-no-reuse", "--budget-minutes", "0.75",
        "--seeds", "0", "--ablation-seeds", "1", "--lanes", "2", "--startup", "2",
        "--work", str(tmp_path / "work"), "--out", str(out),
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    data = json.loads((out / "search.json").read_text())
    runs = {r["arm"]: r for r in data["runs"]}
    assert set(runs) == {"coupled", "coupled-tuned", "autorl", "autorl-no-reuse"}
    for arm, r in runs.items():
        assert r["trials_finished"] >= 1 and r["curve"], arm  # at least one best trial, tested on held-out seeds
        times = [p["seconds"] for p in r["curve"]]
        assert times == sorted(times) and times[-1] <= 0.75 * 60
        assert all(p["tuning_value"] < q["tuning_value"] for p, q in zip(r["curve"], r["curve"][1:], strict=False))
        assert r["cpu"] and r["precision"] in ("fp32", "bf16") and len(r["load_average"]["before"]) == 3
        assert r["matmul_gflops_fp32"] > 0  # the core's speed: machines of one CPU model differ
    assert runs["coupled"]["spec"]["latent"]["learning_rate"] == 1e-4  # d3rlpy's default, not a handicap
    assert runs["coupled"]["cvae_trainings"] == runs["coupled"]["trials_finished"]  # one CVAE per trial
    assert {"learning_rate", "warmup_fraction"} <= set(runs["coupled-tuned"]["curve"][0]["params"])
    assert runs["autorl"]["cvae_trainings"] <= 1  # the registry: once per latent key
    assert runs["autorl-no-reuse"]["cvae_trainings"] == runs["autorl-no-reuse"]["trials_finished"]
    s = data["summary"]
    assert s["reference"] == max(
        r["final_test_reward"] for r in data["runs"] if r["final_test_reward"] is not None
    )  # one seed each: the best arm's median is its only final
    assert set(s["targets"]) == {"50%", "75%", "90%"} and "random_score" in s
    md = (out / "search.md").read_text()
    assert "autorl against coupled-tuned" in md and "Where the speed and the quality come from" in md
    assert "| `coupled-tuned` | 0 |" in md  # one row per run, with its core's speed and load
    assert (out / "search.html").exists() and (out / "COMMAND.txt").exists()
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 4
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)  # resumes: runs nothing
    assert again.returncode == 0, again.stderr[-3000:]
    assert "0 runs to do (4 done)" in again.stdout
    assert (out / "runs.jsonl").read_text().splitlines() == lines
    # --report runs nothing: an arm not yet run is listed as left, and the outputs cover the recorded runs
    (out / "search.json").unlink()
    report = [*cmd, "--arms", "coupled", "coupled-tuned", "autorl", "autorl-no-reuse", "autorl-no-batch", "--report"]
    res = subprocess.run(report, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "--report: 1 runs left, not run: autorl-no-batch seed 0" in res.stdout
    assert (out / "runs.jsonl").read_text().splitlines() == lines
    assert len(json.loads((out / "search.json").read_text())["runs"]) == 4
    assert "--report" not in (out / "COMMAND.txt").read_text()


def test_an_arm_takes_ctrl_c_even_when_the_benchmark_was_started_with_sigint_ignored() -> None:
    import signal

    show = [sys.executable, "-c", "import signal; print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)"]
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as under `nohup python benchmarks/search.py … &`
    try:
        inherited = subprocess.run(show, capture_output=True, text=True, check=True).stdout.strip()
        arm = subprocess.run(
            show, capture_output=True, text=True, check=True, preexec_fn=lambda: search.arm_process_setup(None)
        ).stdout.strip()
    finally:
        signal.signal(signal.SIGINT, previous)
    assert inherited == "False"  # without the set-up the SIGINT at B would be ignored
    assert arm == "True"
