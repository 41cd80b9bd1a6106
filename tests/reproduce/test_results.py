"""The table maths (autorl.reproduce._results): the paper's statistic, tests, CIs, speed-ups, correlations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from autorl import reproduce as rp
from autorl.reproduce import CONFIGURATION_NAMES, RunResult, summarize_runs
from tests.reproduce.reproduce_helpers import STUDIES, fake_run, fake_runs


def test_single_seed_table_is_the_papers_statistic_with_a_labelled_mann_whitney() -> None:
    base = fake_run("baseline", 0, (-10.0,) * 5 + (-12.0,) * 5, steps=300, recon=None)
    better = fake_run("adaptive-6-10k", 0, (-8.0,) * 10, steps=100)
    cons = fake_run("adaptive-3-5k", 0, (-9.0,) * 5 + (-11.0,) * 5, steps=250)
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
    runs = fake_runs(3)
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
    runs = [fake_run("fixed", s, (-1.0 - s, -1.0 - s), steps=100 * (s + 1), recon=0.1 + 0.01 * s) for s in range(4)]
    cor = rp.run_correlations([*runs, fake_run("baseline", 0, (-1.0, -1.0), recon=None)])
    assert cor["n_runs"] == 4
    assert cor["recon_vs_reward"]["rho"] == pytest.approx(-1.0)  # lower loss, higher reward
    assert cor["cvae_steps_vs_reward"]["rho"] == pytest.approx(-1.0)
    assert rp.run_correlations(runs[:2]) == {
        "n_runs": 2,
        "recon_tail_steps": None,
        "recon_vs_reward": None,
        "cvae_steps_vs_reward": None,
    }


def test_table_without_baseline_has_no_changes() -> None:
    rows = summarize_runs([fake_run("fixed", 0, (-1.0, -2.0))], rng=np.random.default_rng(0))
    assert rows[0].change_vs_baseline_pct is None and rows[0].test is None


def test_the_final_loss_is_compared_over_the_same_tail_for_every_configuration() -> None:
    """``fixed``'s registry loss averages the config's default W (5,000 updates), an adaptive run's its own W:
    the table and the recon-vs-reward correlation use the same last-N-updates tail for all runs instead."""
    falling = [1.0 - 0.01 * i for i in range(100)]  # block means of a loss still falling, every 10 updates

    def run(name: str, s: int, reward: float, registry_loss: float) -> RunResult:
        r = fake_run(name, s, (reward, reward), steps=1000, recon=registry_loss)
        return dataclasses.replace(r, loss_curve={"every": 10, "recon": falling})

    runs = [run("fixed", s, -1.0 - s, registry_loss=0.9) for s in range(3)]
    runs += [run("adaptive-3-5k", s, -2.0 - s, registry_loss=0.1 + 0.01 * s) for s in range(3)]
    rows = {r.name: r for r in summarize_runs(runs, rng=np.random.default_rng(0), recon_tail_steps=50)}
    assert rows["fixed"].final_recon_loss == pytest.approx(0.9)
    assert rows["fixed"].recon_tail_loss == pytest.approx(np.mean(falling[-5:]))
    assert rows["adaptive-3-5k"].recon_tail_loss == pytest.approx(rows["fixed"].recon_tail_loss)
    same_tail = rp.run_correlations(runs, recon_tail_steps=50)
    assert same_tail["recon_tail_steps"] == 50 and same_tail["recon_vs_reward"] is None  # all tails equal
    own_tail = rp.run_correlations(runs)
    assert own_tail["recon_vs_reward"]["rho"] > 0  # the registry losses alone: "higher loss, higher reward"
    plan = rp.plan_reproduction(rp.load_reproduce_spec(STUDIES / "reproduce-reach-ddpg.yaml"), "cpu")
    assert rp.recon_tail_steps(plan) == 500
