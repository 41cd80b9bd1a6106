"""The paper reproduction (Section 4.3): spec, plan, resume, table maths, figures, and smoke runs.

Fast tests use fake run results (no training); the ``slow`` tests run every Fetch task's
five configurations end to end at ``smoke`` scale through the CLI.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from autorl import reproduce as rp
from autorl.cli import app
from autorl.errors import SpecError
from autorl.report import results_markdown, write_results_tables
from autorl.reproduce import (
    CONFIGURATION_NAMES,
    ReproduceResult,
    RunResult,
    load_reproduce_spec,
    parse_reproduce_spec,
    plan_reproduction,
    summarize_runs,
    write_results_json,
)
from autorl.reproduce import _reproduce as driver

STUDIES = Path(__file__).resolve().parents[2] / "studies"
TASK_SPECS = {
    "FetchReachDense": "reproduce-reach.yaml",
    "FetchPushDense": "reproduce-push.yaml",
    "FetchPickAndPlaceDense": "reproduce-pickandplace.yaml",
    "FetchSlideDense": "reproduce-slide.yaml",
}
runner = CliRunner()


def _spec(**overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "name": "t",
        "task": "FetchReachDense",
        "scales": {"smoke": {"total_steps": 600, "window_scale": 0.004, "dataset": {"collect": {"episodes": 20}}}},
    }
    body.update(overrides)
    return {"reproduce": body}


def _run(
    name: str,
    s: int,
    per_seed: tuple[float, ...],
    *,
    steps: int = 100,
    seconds: float = 1.0,
    recon: float | None = 0.1,
    reused: bool = False,
    key: str = "k",
) -> RunResult:
    kind_coupled = name == "baseline"
    return RunResult(
        name=name,
        seed_index=s,
        seed=s,
        run_key=key,
        eval_seeds=tuple(range(len(per_seed))),
        per_seed=per_seed,
        episode_rewards=tuple((v, v) for v in per_seed),
        success_rate=0.5,
        cvae_key=None if kind_coupled else f"cvae-{name}-{s}",
        cvae_reused=reused,
        cvae_steps=steps,
        cvae_seconds=seconds,
        cvae_stop_reason="coupled" if kind_coupled else "plateau",
        final_recon_loss=None if kind_coupled else recon,
        plateau_checks=(
            {"step": 40, "mu_prev": 1.0, "mu_curr": 0.5, "delta": 0.5, "counter": 0},
            {"step": 60, "mu_prev": 0.5, "mu_curr": 0.49, "delta": 0.02, "counter": 1},
        ),
        loss_curve={"every": 10, "recon": [1.0, 0.5, 0.3]},
    )


def _fake_runs(n_seeds: int) -> list[RunResult]:
    rng = np.random.default_rng(1)
    steps = {"baseline": 300, "fixed": 300, "adaptive-3-5k": 240, "adaptive-6-10k": 120, "adaptive-10-15k": 60}
    offset = {"baseline": -10.0, "fixed": -10.5, "adaptive-3-5k": -9.5, "adaptive-6-10k": -8.0, "adaptive-10-15k": -9.0}
    return [
        _run(n, s, tuple(float(x) for x in offset[n] + rng.normal(0, 0.3, 10)), steps=steps[n], seconds=steps[n] / 100)
        for s in range(n_seeds)
        for n in CONFIGURATION_NAMES
    ]


def _fake_result(tmp_path: Path, n_seeds: int = 1) -> ReproduceResult:
    spec = load_reproduce_spec(STUDIES / "reproduce-reach.yaml")
    plan = plan_reproduction(spec, "smoke")
    runs = _fake_runs(n_seeds)
    return ReproduceResult(
        plan=plan,
        train_seeds=n_seeds,
        configurations=summarize_runs(runs, order=CONFIGURATION_NAMES, rng=np.random.default_rng(0)),
        runs=tuple(runs),
        out_dir=tmp_path / "FetchReachDense-smoke",
        dataset={
            "path": "x.h5",
            "fingerprint": "f",
            "episodes": 20,
            "transitions": 400,
            "behaviour_policy": "scripted",
        },
        distilled={"key": "d", "episodes": 10, "transitions": 200, "alpha": 0.5, "k": 40},
        command="autorl reproduce studies/reproduce-reach.yaml --scale smoke",
    )


# -- spec and plan -------------------------------------------------------------------------
@pytest.mark.parametrize("task", sorted(TASK_SPECS))
def test_shipped_specs_plan_the_five_configurations(task: str) -> None:
    spec = load_reproduce_spec(STUDIES / TASK_SPECS[task])
    assert spec.task == task
    assert set(spec.scales) == {"smoke", "cpu", "paper"}
    for scale in ("smoke", "cpu", "paper"):
        plan = plan_reproduction(spec, scale)
        assert [c.name for c in plan.configurations] == list(CONFIGURATION_NAMES)
        assert plan.warmup_steps + plan.policy_steps == plan.total_steps
        assert plan.warmup_steps == round(0.5 * plan.total_steps)
        fixed = plan.configuration("fixed")
        assert fixed.cvae_fixed_steps == plan.warmup_steps  # "for the baseline's warm-up steps"
        for c in plan.configurations[2:]:
            assert c.window == max(1, round(c.window_paper * plan.window_scale))
            assert c.patience == 2 and c.cvae_max_steps == plan.warmup_steps
    paper = plan_reproduction(spec, "paper")
    assert paper.total_steps == 1_000_000 and paper.window_scale == 1.0
    assert [c.window for c in paper.configurations[2:]] == [5_000, 10_000, 15_000]
    assert spec.scale("paper").dataset.collect.behaviour == "ddpg-her"
    cpu = plan_reproduction(spec, "cpu")
    assert [c.window for c in cpu.configurations[2:]] == [500, 1_000, 1_500]
    assert cpu.evaluation["n_seeds"] == 10 and cpu.evaluation["n_episodes"] == 10


def test_cvae_configs_match_the_paper() -> None:
    plan = plan_reproduction(load_reproduce_spec(STUDIES / "reproduce-reach.yaml"), "cpu")
    fixed = plan.cvae_config("fixed", 1)
    assert fixed.mode == "fixed" and fixed.fixed_steps == 10_000 and fixed.seed == 1
    ad = plan.cvae_config("adaptive-6-10k", 2)
    assert (ad.delta, ad.window, ad.patience, ad.max_steps, ad.seed) == (0.06, 1_000, 2, 10_000, 2)
    coupled = plan.coupled_config()
    assert coupled.resolve_warmup(plan.total_steps) == plan.warmup_steps
    assert coupled.hidden_units == ad.hidden_units and coupled.learning_rate == ad.learning_rate
    assert coupled.beta == ad.beta
    with pytest.raises(ValueError):
        plan.cvae_config("baseline", 0)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (
            _spec(scales={"smoke": {"total_steps": 1, "window_scale": 0.1, "dataset": {"collect": {"episodes": 2}}}}),
            "scales.smoke.total_steps: must be ≥ 2",
        ),
        (
            _spec(
                scales={
                    "smoke": {
                        "total_steps": 600,
                        "window_scale": 0.004,
                        "dataset": {"collect": {"episodes": 2}},
                        "x": 1,
                    }
                }
            ),
            "scales.smoke.x: unknown key",
        ),
        (
            _spec(scales={"smoke": {"total_steps": 600, "window_scale": 0.1, "dataset": {"collect": {"episodes": 2}}}}),
            "scales.smoke.window_scale: adaptive-3-5k uses W = 500",
        ),
        (
            _spec(
                scales={"smoke": {"total_steps": 600, "window_scale": 0.004, "dataset": {"collect": {"episodes": 0}}}}
            ),
            "scales.smoke.dataset.collect.episodes: must be an integer ≥ 1, got 0",
        ),
        (
            _spec(
                scales={"tiny": {"total_steps": 600, "window_scale": 0.004, "dataset": {"collect": {"episodes": 2}}}}
            ),
            "scales.tiny:",
        ),
        (_spec(alpha=0.0), "alpha: must be > 0"),
        (_spec(task="FetchNope"), "task:"),
        (_spec(policy={"gamma": 2.0}), "policy.gamma: must be in (0, 1]"),
        (_spec(policy={"nope": 1}), "policy.nope: unknown key; known: "),
        (_spec(adaptive=[{"delta": 0.03, "window": 5000}, {"delta": 0.03, "window": 5000}]), "adaptive:"),
        ({"name": "no top-level key"}, "single top-level key 'reproduce'"),
    ],
)
def test_spec_errors_name_the_key_path(body: dict[str, Any], message: str) -> None:
    with pytest.raises(SpecError) as err:
        parse_reproduce_spec(body, source="s.yaml")
    assert str(err.value).startswith("s.yaml: ")
    assert message in str(err.value)


def test_unknown_scale_and_missing_scale() -> None:
    spec = parse_reproduce_spec(_spec())
    with pytest.raises(SpecError, match="scale: must be one of"):
        plan_reproduction(spec, "huge")
    with pytest.raises(SpecError, match=r"scales\.cpu: this spec defines only smoke"):
        plan_reproduction(spec, "cpu")


def test_adaptive_names() -> None:
    assert rp.adaptive_name(0.03, 5_000) == "adaptive-3-5k"
    assert rp.adaptive_name(0.06, 10_000) == "adaptive-6-10k"
    assert rp.adaptive_name(0.10, 15_000) == "adaptive-10-15k"
    assert plan_reproduction(parse_reproduce_spec(_spec()), "smoke").conservative == "adaptive-3-5k"


def test_study_spec_test_skips_reproduction_specs() -> None:
    for name in TASK_SPECS.values():
        assert list(yaml.safe_load((STUDIES / name).read_text())) == ["reproduce"]


# -- the table maths -----------------------------------------------------------------------
def test_single_seed_table_is_the_papers_statistic_with_a_labelled_mann_whitney() -> None:
    base = _run("baseline", 0, (-10.0,) * 5 + (-12.0,) * 5, steps=300, recon=None)
    better = _run("adaptive-6-10k", 0, (-8.0,) * 10, steps=100)
    cons = _run("adaptive-3-5k", 0, (-9.0,) * 5 + (-11.0,) * 5, steps=250)
    rows = {r.name: r for r in summarize_runs([base, cons, better], rng=np.random.default_rng(0))}
    b, a, c = rows["baseline"], rows["adaptive-6-10k"], rows["adaptive-3-5k"]
    assert b.reward_mean == pytest.approx(-11.0) and b.reward_std == pytest.approx(1.0)  # ddof=0 (A.3)
    assert b.change_vs_baseline_pct == pytest.approx(0.0) and b.test is None
    assert a.change_vs_baseline_pct == pytest.approx(100 * 3 / 11)  # less negative = better
    assert a.std_change_vs_baseline_pct == pytest.approx(-100.0)
    assert a.stability_change_pct == pytest.approx(100.0)
    assert c.reward_mean == pytest.approx(-10.0) and c.change_vs_baseline_pct == pytest.approx(100 / 11)
    assert a.test is not None and a.test["name"] == "mann_whitney_u" and a.test["n"] == [10, 10]
    assert "evaluation variability only" in a.test["scope"]
    assert 0 <= a.test["p_value"] < 0.01
    assert a.reward_std_train is None and a.ci95_train is None
    assert a.ci95 == (pytest.approx(-8.0), pytest.approx(-8.0))
    assert b.ci95[0] <= b.reward_mean <= b.ci95[1]
    assert b.final_recon_loss is None and a.final_recon_loss == pytest.approx(0.1)
    assert a.speedup_vs_conservative == pytest.approx(2.5)  # 250 / 100 CVAE steps
    assert c.speedup_vs_conservative == pytest.approx(1.0) and b.speedup_vs_conservative is None
    assert b.iqm == pytest.approx(-11.0)


def test_multi_seed_table_uses_welch_on_training_seed_means() -> None:
    runs = _fake_runs(3)
    rows = {r.name: r for r in summarize_runs(runs, order=CONFIGURATION_NAMES, rng=np.random.default_rng(0))}
    a = rows["adaptive-6-10k"]
    seed_means = [r.reward_mean for r in runs if r.name == "adaptive-6-10k"]
    assert a.train_seeds == (0, 1, 2) and a.per_train_seed == pytest.approx(tuple(seed_means))
    assert a.reward_mean == pytest.approx(np.mean(seed_means))
    assert a.reward_std_train == pytest.approx(np.std(seed_means, ddof=1))
    assert a.test is not None and a.test["name"] == "welch_t" and a.test["n"] == [3, 3]
    assert a.test["p_value"] < 0.05  # -8 vs -10 with 0.3 noise
    assert a.ci95_train is not None and a.ci95_train[0] < a.reward_mean < a.ci95_train[1]
    assert a.ci95[0] < a.reward_mean < a.ci95[1]
    assert a.speedup_vs_conservative == pytest.approx(2.0)
    assert list(rows) == list(CONFIGURATION_NAMES)


def test_correlations_need_varied_decoupled_runs() -> None:
    runs = [_run("fixed", s, (-1.0 - s, -1.0 - s), steps=100 * (s + 1), recon=0.1 + 0.01 * s) for s in range(4)]
    cor = rp.run_correlations([*runs, _run("baseline", 0, (-1.0, -1.0), recon=None)])
    assert cor["n_runs"] == 4
    assert cor["recon_vs_reward"]["rho"] == pytest.approx(-1.0)  # lower loss, higher reward
    assert cor["cvae_steps_vs_reward"]["rho"] == pytest.approx(-1.0)
    assert rp.run_correlations(runs[:2]) == {"n_runs": 2, "recon_vs_reward": None, "cvae_steps_vs_reward": None}


def test_table_without_baseline_has_no_changes() -> None:
    rows = summarize_runs([_run("fixed", 0, (-1.0, -2.0))], rng=np.random.default_rng(0))
    assert rows[0].change_vs_baseline_pct is None and rows[0].test is None


def test_results_files(tmp_path: Path) -> None:
    result = _fake_result(tmp_path, n_seeds=2)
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
    assert not list(result.out_dir.glob(".*.tmp"))


# -- resume --------------------------------------------------------------------------------
def test_run_files_round_trip_and_resume(tmp_path: Path) -> None:
    run = _run("fixed", 1, (-1.0, float("nan")), key="abc")
    path = rp.write_run(tmp_path, run)
    assert path == tmp_path / "runs" / "fixed-seed1.json"
    back = rp.read_run(tmp_path, "fixed", 1, run_key="abc")
    assert back is not None and back.per_seed[0] == -1.0 and math.isnan(back.per_seed[1])  # NaN ↔ null
    assert rp.read_run(tmp_path, "fixed", 1, run_key="other") is None  # stale: settings changed
    (tmp_path / "runs" / "baseline-seed0.json").write_text("{ truncated")
    done, todo = rp.pending_runs(tmp_path, {("fixed", 1): "abc", ("baseline", 0): "k", ("fixed", 0): "k"})
    assert list(done) == [("fixed", 1)]
    assert todo == [("baseline", 0), ("fixed", 0)]


def test_run_key_tracks_what_determines_a_run() -> None:
    spec = parse_reproduce_spec(_spec())
    plan = plan_reproduction(spec, "smoke")
    k = rp.run_key(plan, "fixed", 0, dataset_fingerprint="a", subset_key="b")
    assert k == rp.run_key(plan, "fixed", 0, dataset_fingerprint="a", subset_key="b")
    assert k != rp.run_key(plan, "fixed", 1, dataset_fingerprint="a", subset_key="b")
    assert k != rp.run_key(plan, "fixed", 0, dataset_fingerprint="z", subset_key="b")
    assert k != rp.run_key(plan, "fixed", 0, dataset_fingerprint="a", subset_key="z")
    # the coupled baseline never sees D′, so a new distillation does not rerun it
    kb = rp.run_key(plan, "baseline", 0, dataset_fingerprint="a", subset_key="b")
    assert kb == rp.run_key(plan, "baseline", 0, dataset_fingerprint="a", subset_key="z")
    longer = plan_reproduction(
        parse_reproduce_spec(
            _spec(
                scales={"smoke": {"total_steps": 800, "window_scale": 0.004, "dataset": {"collect": {"episodes": 20}}}}
            )
        ),
        "smoke",
    )
    assert k != rp.run_key(longer, "fixed", 0, dataset_fingerprint="a", subset_key="b")


def test_driver_resumes_and_only_runs_missing_jobs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from autorl.data import make_synthetic_dataset, save_dataset

    data = tmp_path / "d.h5"
    save_dataset(make_synthetic_dataset(task="FetchReachDense", n_episodes=12, seed=0), data)
    body = _spec(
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
        run = _run(job.name, job.seed_index, (-5.0, -6.0), key=job.run_key)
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


# -- figures -------------------------------------------------------------------------------
def test_figure_infos(tmp_path: Path) -> None:
    from autorl.report import cvae_loss_info, plateau_info, reward_info

    result = _fake_result(tmp_path, n_seeds=2)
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

    result = _fake_result(tmp_path)
    paths = write_paper_figures(result, png=False)
    for key in ("figure2", "figure3", "figure4", "figure5", "figures"):
        assert paths[key].is_file() and paths[key].stat().st_size > 1000
    assert "K sweep not available" in paths["figure5"].read_text()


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
