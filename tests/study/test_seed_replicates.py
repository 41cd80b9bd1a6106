"""Seed-robust trials (budget.seeds_per_trial): a trial is S members of one batch, one Optuna trial."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pytest
from optuna.trial import TrialState

from autorl.study import Objective, aggregate, compute_report, member_seeds, parse_spec, spec_hash
from autorl.study._batched import optimize_batched
from autorl.study._ledger import TrialCompute

_BUDGET = {"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2}


def _study(spec: Any, **kwargs: Any) -> optuna.Study:
    from autorl._optuna_compat import open_optuna_storage
    from autorl.study import Ledger

    Ledger(spec.storage_url).dispose()
    return optuna.create_study(
        study_name=spec.name,
        storage=open_optuna_storage(spec.storage_url, heartbeat=spec.storage.heartbeat),
        direction="maximize",
        **kwargs,
    )


def _run(spec: Any, study: optuna.Study, n_trials: int) -> list[str]:
    lines: list[str] = []
    objective = Objective(spec, vectorization="sync", log=lines.append)
    try:
        optimize_batched(study, objective, n_trials=n_trials, batch=spec.budget.batch, log=lines.append)
    finally:
        objective.close()
    return lines


def _reported(lines: list[str], trial: int, step: int) -> tuple[float, list[float]]:
    """The aggregate and per-seed values of one trial's report at ``step``, as its log line says."""
    pattern = rf"^trial {trial}: step {step}/\d+ reward (\S+) \(mean of \d+ seeds: ([^)]*)\)"
    line = next(m for m in (re.match(pattern, x) for x in lines) if m)
    return float(line.group(1)), [float(v) for v in line.group(2).split(", ")]


def test_member_seeds_keep_the_study_seed_first_and_are_distinct(spec_data: Any) -> None:
    spec = parse_spec(spec_data(seed=7, budget={**_BUDGET, "n_trials": 3, "batch": 4, "seeds_per_trial": 4}))
    a, b = member_seeds(spec, 0), member_seeds(spec, 1)
    assert a[0] == b[0] == 7  # member 0: the study's seed, as every one-seed trial trains
    assert len(set(a) | set(b)) == 7  # the others distinct within and across trials
    assert member_seeds(spec, 0) == a  # a pure function of (study seed, trial, member)
    one = parse_spec(spec_data(seed=7))
    assert member_seeds(one, 5) == (7,)


def test_aggregates() -> None:
    values = [1.0, 2.0, 3.0, 4.0, 100.0, 5.0, 6.0, 7.0]
    assert aggregate(values, "mean") == pytest.approx(np.mean(values))
    assert aggregate(values, "median") == pytest.approx(4.5)
    assert aggregate(values, "iqm") == pytest.approx(np.mean([3.0, 4.0, 5.0, 6.0]))  # the middle 50%
    assert aggregate([2.0], "iqm") == 2.0
    np.testing.assert_allclose(aggregate([[1.0, 5.0], [3.0, 7.0]], "mean"), [2.0, 6.0])  # episode by episode


def test_three_seed_trials_are_members_of_one_batch_with_one_optuna_trial(spec_data: Any, tmp_path: Path) -> None:
    data = spec_data(budget={**_BUDGET, "n_trials": 3, "batch": 6, "seeds_per_trial": 3}, evaluation={"test_top_k": 1})
    spec = parse_spec(data)
    study = _study(spec, sampler=optuna.samplers.RandomSampler(seed=0))
    study.enqueue_trial({"delta": 0.05, "actor_learning_rate": 3e-4})
    lines = _run(spec, study, 3)

    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 3  # one Optuna trial per configuration
    rows = {r.trial_number: r for r in compute_report(spec.storage_url, spec.name).trials}
    for t in trials:
        a = t.user_attrs
        assert a["seeds"] == list(member_seeds(spec, t.number)) and len(set(a["seeds"])) == 3
        assert a["seed_values"] == pytest.approx(
            _reported(lines, t.number, 20)[1], abs=1e-3
        )  # the members' final values
        assert t.value == pytest.approx(np.mean(a["seed_values"]))  # what the sampler saw: their mean
        for step in (10, 20):  # every intermediate report is the members' values aggregated
            value, members = _reported(lines, t.number, step)
            assert t.intermediate_values[step] == pytest.approx(np.mean(members), abs=1e-3)
            assert t.intermediate_values[step] == pytest.approx(value, abs=1e-3)
        lo, hi = a["seed_value_ci95"]
        assert lo < t.value < hi and a["seed_value_std"] > 0  # the seeds differ: they are distinct trainings
        assert a["seed_failures"] is None and a["policy_steps"] == 20
        # the ledger: every seed's compute, and as coupled equivalent three stock trials
        row = rows[t.number]
        assert row.seeds == 3 and row.policy_steps == 60 and row.planned_policy_steps == 60
    assert len({r.cvae_key for r in rows.values()}) <= 2  # the seeds share their trial's CVAE (δ has 2 choices)
    assert sum(not r.cvae_reused for r in rows.values()) == len({r.cvae_key for r in rows.values()})

    # S = 1 keeps today's seeding: member 0 of the enqueued trial is that trial trained alone
    one = parse_spec({**data, "name": "one-seed", "budget": {**_BUDGET, "n_trials": 1, "batch": 2}})
    single = _study(one)
    single.enqueue_trial({"delta": 0.05, "actor_learning_rate": 3e-4})
    _run(one, single, 1)
    assert single.trials[0].value == pytest.approx(trials[0].user_attrs["seed_values"][0], rel=1e-4, abs=1e-4)

    # held-out tests test every seed's policy; the trial's test score is their mean
    from autorl.study import test_trials

    [tested] = test_trials(study, spec, top_k=1, seeds=[100], n_episodes=2, vectorization="sync")
    best = study.best_trial
    fresh = optuna.load_study(study_name=spec.name, storage=spec.storage_url).trials[best.number]
    rewards = fresh.user_attrs["test_seed_rewards"]
    assert len(rewards) == 3 and all(isinstance(r, float) for r in rewards)
    assert fresh.user_attrs["test_reward_mean"] == pytest.approx(np.mean(rewards)) == pytest.approx(tested.reward_mean)
    assert len(fresh.user_attrs["policy_artifact_ids"]) == 3

    # export --best: the best-tuned seed, said so, every seed's scores listed; --all-seeds: each seed
    import yaml
    from typer.testing import CliRunner

    from autorl.cli import app

    (tmp_path / "s.yaml").write_text(yaml.safe_dump(data))
    args = ["--storage", spec.storage_url, "--artifacts", str(spec.artifacts_dir), "--spec", str(tmp_path / "s.yaml")]
    res = CliRunner().invoke(app, ["export", spec.name, "--best", "--out", str(tmp_path / "best"), *args])
    assert res.exit_code == 0, res.output
    card = json.loads((tmp_path / "best" / "model_card.json").read_text())
    member = fresh.user_attrs["policy_member"]
    assert member == int(np.argmax(fresh.user_attrs["seed_values"]))
    assert card["seeds"]["exported_member"] == member and "best tuning score" in card["seeds"]["why"]
    assert [m["test_reward_mean"] for m in card["seeds"]["members"]] == pytest.approx(rewards)
    assert card["policy"]["seed"] == fresh.user_attrs["seeds"][member] == card["run"]["seed"]
    res = CliRunner().invoke(app, ["export", spec.name, "--best", "--all-seeds", "--out", str(tmp_path / "all"), *args])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "all").iterdir()) == ["seed-0", "seed-1", "seed-2"]
    seeds = [
        json.loads((tmp_path / "all" / f"seed-{j}" / "model_card.json").read_text())["policy"]["seed"] for j in range(3)
    ]
    assert seeds == fresh.user_attrs["seeds"]
    assert (tmp_path / "all" / f"seed-{member}" / "policy.d3").read_bytes() == (
        tmp_path / "best" / "policy.d3"
    ).read_bytes()


class _PruneTrialOneAtTen(optuna.pruners.BasePruner):
    def prune(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> bool:
        return trial.number == 1 and max(trial.intermediate_values, default=0) >= 10


def test_pruning_stops_all_of_a_trials_seeds_and_whole_trials_refill(spec_data: Any) -> None:
    spec = parse_spec(
        spec_data(budget={**_BUDGET, "policy_steps": 30, "n_trials": 4, "batch": 4, "seeds_per_trial": 2})
    )
    study = _study(spec, sampler=optuna.samplers.RandomSampler(seed=0), pruner=_PruneTrialOneAtTen())
    lines = _run(spec, study, 4)
    states = {t.number: t.state for t in study.get_trials()}
    assert states == {0: TrialState.COMPLETE, 1: TrialState.PRUNED, 2: TrialState.COMPLETE, 3: TrialState.COMPLETE}
    assert not [x for x in lines if x.startswith("trial 1: step 20")]
    row = next(r for r in compute_report(spec.storage_url, spec.name).trials if r.trial_number == 1)
    assert row.state == "pruned" and row.seeds == 2 and row.policy_steps == 20  # both seeds stopped at step 10
    assert row.planned_policy_steps == 60  # priced as two stock trials planned to 30 steps

    def at(text: str) -> int:
        return next(i for i, line in enumerate(lines) if text in line)

    # trial 1's two slots went to trial 3 (a whole trial) while trial 2 trained on
    assert at("trial 1: pruned") < at("trial 3: step 10/30") < at("trial 2: step 30/30")


def test_a_member_whose_loss_goes_non_finite_fails_its_seed_not_its_trial(
    spec_data: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from autorl.policy import BatchedPLAS

    update = BatchedPLAS.update

    def poisoned(self: BatchedPLAS) -> Any:  # member 1 of trial 0 (slot 1) diverges at step 15; trial 1 all
        out = update(self)
        for slot in range(len(out.critic)):
            if int(self.policy_steps[slot]) >= 15 and (slot == 1 or bad_trial[0]):
                out.critic[slot] = float("nan")
        return out

    bad_trial = [False]
    monkeypatch.setattr(BatchedPLAS, "update", poisoned)
    spec = parse_spec(
        spec_data(budget={**_BUDGET, "n_trials": 1, "batch": 2, "seeds_per_trial": 2}, evaluation={"test_top_k": 1})
    )
    study = _study(spec)
    _run(spec, study, 1)
    [t] = study.get_trials()
    assert t.state == TrialState.COMPLETE
    a = t.user_attrs
    assert a["seed_values"][1] is None and "loss/critic became nan" in a["seed_failures"][1]
    assert a["seed_failures"][0] is None
    assert t.value == pytest.approx(a["seed_values"][0])  # the seeds that finished, aggregated
    assert a["policy_artifact_ids"][1] is None and a["policy_member"] == 0

    bad_trial[0] = True  # every seed diverges: the trial is pruned, as a one-seed trial is
    spec2 = parse_spec(
        spec_data(
            name="all-bad",
            budget={**_BUDGET, "n_trials": 1, "batch": 2, "seeds_per_trial": 2},
            evaluation={"test_top_k": 1},
        )
    )
    study2 = _study(spec2)
    _run(spec2, study2, 1)
    [t2] = study2.get_trials()
    assert t2.state == TrialState.PRUNED and "every seed" in t2.user_attrs["pruned_reason"]


def test_ledger_row_of_seeds_prices_one_stock_trial_per_seed() -> None:
    base = dict(
        study_name="s", trial_number=0, state="complete", cvae_key="k", subset_key=None, cvae_reused=False,
        cvae_steps=100, cvae_seconds=10.0, cvae_seconds_saved=0.0, artifact_steps=100, artifact_seconds=10.0,
        distill_seconds=1.0, policy_steps=50, policy_seconds=2.0, eval_seconds=1.0, planned_policy_steps=50,
        reference_policy_seconds=5.0,
    )  # fmt: skip
    one = TrialCompute(**base)  # type: ignore[arg-type]
    three = TrialCompute(
        **{
            **base,
            "policy_steps": 150,
            "policy_seconds": 6.0,
            "eval_seconds": 3.0,
            "planned_policy_steps": 150,
            "reference_policy_seconds": 15.0,
            "seeds": 3,
        }
    )  # type: ignore[arg-type]
    stock = one.coupled_equivalent_seconds  # 50 warm-up steps at 0.1 s + 5 + 1
    assert three.coupled_equivalent_seconds == pytest.approx(3 * stock)
    assert three.actual_seconds == pytest.approx(1.0 + 10.0 + 6.0 + 3.0)  # one distillation and CVAE


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--seeds-per-trial", "0"], "seeds_per_trial"),
        (["--seeds-per-trial", "3", "--batch", "2"], "--batch 3"),
        (["--seeds-per-trial", "3", "--batch", "4"], "multiple of 3"),
    ],
)
def test_bad_seeds_per_trial_is_one_line_exit_2(spec_data: Any, tmp_path: Path, args: list[str], needle: str) -> None:
    import yaml
    from typer.testing import CliRunner

    from autorl.cli import app

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(spec_data()))
    res = CliRunner().invoke(app, ["optimize", str(path), *args])
    assert res.exit_code == 2, res.output
    assert needle in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "study.db").exists()  # refused before anything ran


def test_seeds_per_trial_is_part_of_the_study_identity_only_when_set(spec_data: Any) -> None:
    base = spec_data(budget={**_BUDGET, "batch": 3})
    one = parse_spec(base)
    assert spec_hash(one) == spec_hash(parse_spec({**base, "budget": {**base["budget"], "seeds_per_trial": 1}}))
    three = parse_spec({**base, "budget": {**base["budget"], "seeds_per_trial": 3}})
    assert spec_hash(three) != spec_hash(one)
    assert spec_hash(one.with_compute(batch=6)) == spec_hash(one)  # the batch size alone is not identity
