"""Batched trials (ask-and-tell, continuous batching): the study looks like a single-trial study."""

from __future__ import annotations

import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import optuna
import pytest
import torch
from optuna.trial import TrialState

from autorl.study import Objective, compute_report, parse_spec
from autorl.study._batched import optimize_batched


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


def test_batch_of_four_with_pruning_refills_slots(spec_data: Any) -> None:
    spec = parse_spec(
        spec_data(
            budget={"policy_steps": 30, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 7},
            pruner={"name": "MedianPruner", "kwargs": {"n_startup_trials": 1, "n_warmup_steps": 0}},
        )
    )
    study = _study(spec, sampler=optuna.samplers.RandomSampler(seed=0), pruner=optuna.pruners.MedianPruner(1, 0))
    objective = Objective(spec, vectorization="sync")
    lines: list[str] = []
    try:
        optimize_batched(study, objective, n_trials=7, batch=4, log=lines.append)
    finally:
        objective.close()
    trials = study.get_trials()
    assert [t.number for t in trials] == list(range(len(trials)))  # contiguous
    states = [t.state for t in trials]
    assert TrialState.RUNNING not in states and TrialState.FAIL not in states
    counted = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) >= 7
    assert any(t.state == TrialState.PRUNED for t in trials)
    # a pruned member's slot was refilled: more than 4 trials ran, and some started after a prune
    assert len(trials) > 4
    rows = compute_report(spec.storage_url, spec.name).trials
    assert sorted(r.trial_number for r in rows) == sorted(t.number for t in counted)  # ledger = Optuna's trials
    # the coupled-equivalent estimate: stock PLAS's full warm-up and single-trial rate (measured by the worker)
    assert {r.planned_policy_steps for r in rows} == {30}
    assert all(r.reference_policy_seconds is not None and r.reference_policy_seconds > 0 for r in rows)
    for t in counted:
        assert t.user_attrs["cvae_key"] and "cvae_reused" in t.user_attrs
        assert t.intermediate_values  # reported at each evaluation
    for t in trials:
        if t.state == TrialState.COMPLETE:
            assert max(t.intermediate_values) == 30 and t.user_attrs["policy_steps"] == 30


class _PruneTrialOneAtTen(optuna.pruners.BasePruner):
    def prune(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> bool:
        return trial.number == 1 and max(trial.intermediate_values, default=0) >= 10


def test_first_trial_trains_alone_and_a_pruned_slot_refills_while_others_train(spec_data: Any) -> None:
    """The batch's first trial trains alone (its value comes after one trial's training), then the batch
    fills; a member pruned at step 10 is replaced at that boundary while its batch mates train on."""
    spec = parse_spec(
        spec_data(budget={"policy_steps": 40, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 1, "n_trials": 5})
    )
    study = _study(spec, sampler=optuna.samplers.RandomSampler(seed=0), pruner=_PruneTrialOneAtTen())
    lines: list[str] = []
    objective = Objective(spec, vectorization="sync", log=lines.append)  # its reporters log each evaluation
    try:
        optimize_batched(study, objective, n_trials=5, batch=3, log=lines.append)
    finally:
        objective.close()

    def at(text: str) -> int:
        return next(i for i, line in enumerate(lines) if text in line)

    first_done = at("trial 0: finished")
    assert not [line for line in lines[:first_done] if " step " in line and not line.startswith("trial 0:")]
    assert at("trial 1: pruned") < at("trial 4: step 10/40")  # the freed slot took a new trial …
    assert at("trial 2: step 10/40") < at("trial 4: step 10/40") < at("trial 2: step 30/40")  # … mid-batch
    assert at("trial 4: step 10/40") < at("trial 2: finished")
    states = {t.number: t.state for t in study.get_trials()}
    assert states == {0: TrialState.COMPLETE, 1: TrialState.PRUNED, 2: TrialState.COMPLETE, 3: TrialState.COMPLETE,
                      4: TrialState.COMPLETE}  # fmt: skip


def test_batched_member_equals_the_single_trial_path(spec_data: Any, tmp_path: Path) -> None:
    """Same params, same seed: a trial trained in a batch of 2 gets the value the single-trial loop gets."""
    data = spec_data(
        budget={"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 2},
        evaluation={"test_top_k": 2},
    )
    spec = parse_spec(data)
    params = [{"delta": 0.05, "actor_learning_rate": 1e-4}, {"delta": 0.05, "actor_learning_rate": 5e-4}]

    single = _study(spec)
    for p in params:
        single.enqueue_trial(p)
    objective = Objective(spec, vectorization="sync")
    try:
        single.optimize(objective, n_trials=2)
    finally:
        objective.close()

    spec2 = parse_spec({**data, "name": "tiny-batched"})
    batched = _study(spec2)
    for p in params:
        batched.enqueue_trial(p)
    objective = Objective(spec2, vectorization="sync")
    try:
        optimize_batched(batched, objective, n_trials=2, batch=2)
    finally:
        objective.close()
    a = {t.params["actor_learning_rate"]: t for t in single.get_trials()}
    b = {t.params["actor_learning_rate"]: t for t in batched.get_trials()}
    for lr in a:
        assert b[lr].value == pytest.approx(a[lr].value, rel=1e-4, abs=1e-4)
        assert b[lr].intermediate_values.keys() == a[lr].intermediate_values.keys()


def test_tpe_asked_k_at_a_time_uses_constant_liar() -> None:
    from autorl.study._optuna import build_sampler
    from autorl.study._spec import OptunaComponentSpec

    tpe = OptunaComponentSpec(name="TPESampler", kwargs={"seed": 0})
    assert build_sampler(tpe, seed=0, concurrent=True)._constant_liar is True
    assert build_sampler(tpe, seed=0)._constant_liar is False
    told = OptunaComponentSpec(name="TPESampler", kwargs={"constant_liar": False})
    assert build_sampler(told, seed=0, concurrent=True)._constant_liar is False  # the spec's choice wins
    assert isinstance(
        build_sampler(OptunaComponentSpec(name="RandomSampler"), seed=0, concurrent=True), optuna.samplers.RandomSampler
    )


def test_cli_optimize_with_batch_runs_the_batched_path(spec_data: Any, tmp_path: Path) -> None:
    import yaml
    from typer.testing import CliRunner

    from autorl.cli import app

    data = spec_data(budget={"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 5})
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    res = CliRunner().invoke(app, ["optimize", str(path), "--batch", "3", "--precision", "fp32", "--json"])
    assert res.exit_code == 0, res.output
    spec = parse_spec(data)
    study = optuna.load_study(study_name=spec.name, storage=spec.storage_url)
    trials = study.get_trials()
    assert [t.number for t in trials] == list(range(len(trials)))
    assert sum(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials) >= 5
    assert TrialState.RUNNING not in [t.state for t in trials]
    rows = compute_report(spec.storage_url, spec.name).trials
    assert len(rows) == sum(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials)
    bad = CliRunner().invoke(app, ["optimize", str(path), "--batch", "0"])
    assert bad.exit_code == 2 and "budget.batch" in bad.stderr


@pytest.mark.slow
def test_a_killed_batched_workers_trials_are_failed_and_retried(spec_data: Any, tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    import yaml

    from autorl._optuna_compat import open_optuna_storage

    url = f"sqlite:///{tmp_path / 'k.db'}"
    data = spec_data(
        storage={"url": url, "artifacts": str(tmp_path / "artifacts"), "heartbeat_interval": 1, "grace_period": 3},
        budget={"policy_steps": 400, "eval_every": 100, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 3, "batch": 2},
        latent={"window": 10, "patience": 1, "max_steps": 30, "hidden_units": [32, 32]},
    )
    spec_path = tmp_path / "spec.yaml"
    spec_path.write_text(yaml.safe_dump(data))
    spec = parse_spec(data)
    optuna.create_study(
        study_name=spec.name, storage=open_optuna_storage(url, heartbeat=spec.storage.heartbeat), direction="maximize"
    )
    cmd = [sys.executable, "-m", "autorl.cli", "worker", str(spec_path), "--storage", url]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    victim = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    study = optuna.load_study(study_name=spec.name, storage=url)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # both slots filled and training
        running = [t for t in study.get_trials(states=(TrialState.RUNNING,)) if "cvae_key" in t.user_attrs]
        if len(running) == 2:
            break
        time.sleep(0.5)
    else:
        victim.kill()
        pytest.fail("the batched worker never had two trials running")
    time.sleep(1.0)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    killed = sorted(t.number for t in running)
    survivor = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert survivor.returncode == 0, survivor.stderr[-2000:]
    trials = optuna.load_study(study_name=spec.name, storage=url).get_trials()
    assert [trials[n].state for n in killed] == [TrialState.FAIL, TrialState.FAIL]
    for n in killed:
        retried = [t for t in trials if optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number(t) == n]
        assert retried and retried[0].state in (TrialState.COMPLETE, TrialState.PRUNED)
    assert not [t for t in trials if t.state == TrialState.RUNNING]


@pytest.mark.parametrize("batch", [1, 2])
def test_a_worker_whose_budget_is_met_waits_for_a_dead_trial_and_runs_its_retry(
    spec_data: Any, tmp_path: Path, batch: int
) -> None:
    """A trial whose worker was killed after its last heartbeat, and a survivor that meets the budget
    before that heartbeat goes stale (a fast machine, CI stop 34): the survivor waits the grace period
    out, fails and re-queues the dead trial, and runs the retry before it leaves (past n_trials). The
    dead trial beats until the survivor has asked for its own trial, so it is never stale at an ask."""
    from autorl._optuna_compat import open_optuna_storage, study_storage, trial_id
    from autorl.study import join_study
    from autorl.study._reaper import mark_study

    url = f"sqlite:///{tmp_path / 'w.db'}"
    data = spec_data(
        storage={"url": url, "artifacts": str(tmp_path / "artifacts"), "heartbeat_interval": 1, "grace_period": 3},
        budget={
            "policy_steps": 20,
            "eval_every": 10,
            "eval_seeds": 1,
            "eval_episodes": 2,
            "n_trials": 1,
            "batch": batch,
        },
        evaluation={"test_top_k": 1},
    )
    spec = parse_spec(data)
    study = optuna.create_study(
        study_name=spec.name, storage=open_optuna_storage(url, heartbeat=spec.storage.heartbeat), direction="maximize"
    )
    mark_study(study, spec.storage.heartbeat)
    dead = study.ask()
    stop = threading.Event()

    def beat_until_the_survivor_asks() -> None:  # its worker lives until the survivor's trial starts, then dies
        storage = study_storage(study)
        while not stop.is_set() and len(study.get_trials(deepcopy=False)) < 2:
            storage.record_heartbeat(trial_id(dead))  # type: ignore[attr-defined]
            stop.wait(0.5)

    beater = threading.Thread(target=beat_until_the_survivor_asks, daemon=True)
    beater.start()
    try:
        join_study(spec, storage=url)
    finally:
        stop.set()
        beater.join()
    trials = optuna.load_study(study_name=spec.name, storage=url).get_trials()
    assert trials[dead.number].state == TrialState.FAIL
    retried = [t for t in trials if optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number(t) == 0]
    assert len(retried) == 1 and retried[0].state in (TrialState.COMPLETE, TrialState.PRUNED)
    finished = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(finished) == 2  # the budget's one trial, and the retry
    assert TrialState.RUNNING not in [t.state for t in trials]


def test_first_round_builds_one_trial_per_latent_space_one_here_the_others_in_children() -> None:
    import torch

    from autorl.study._batched import _side_by_side

    here: list[int] = []
    started: list[int] = []

    def build(trial: Any, run_spec: Any) -> tuple[Any, float]:
        assert torch.get_num_threads() == 1  # one thread while the children train beside it
        assert started == [2]  # the child was started before this process began its own
        here.append(trial.number)
        return (run_spec.cvae, 0.0)

    waited: list[int] = []

    def child(trial: Any, run_spec: Any) -> Any:
        started.append(trial.number)

        def get() -> tuple[Any, float]:
            waited.append(trial.number)
            raise RuntimeError("child failed")

        return get

    asked = [
        (SimpleNamespace(number=n), SimpleNamespace(distill="d", cvae=delta))
        for n, delta in ((0, 0.03), (1, 0.03), (2, 0.1))
    ]
    threads = torch.get_num_threads()
    out = _side_by_side(asked, build, cores=2, threads=2, child=child)  # type: ignore[arg-type]
    assert here == [0] and sorted(out) == [0, 2]
    assert waited == []  # not waited for yet: the first trial trains while the child still trains
    assert out[0]() == (0.03, 0.0)
    for _ in range(2):
        with pytest.raises(RuntimeError, match="child failed"):  # its error reaches that trial, later
            out[2]()
    assert waited == [2]  # once
    assert torch.get_num_threads() == threads  # restored
    assert _side_by_side(asked, build, cores=1, threads=2, child=child) == {}  # type: ignore[arg-type]
    assert _side_by_side(asked, build, cores=2, threads=1, child=child) == {}  # type: ignore[arg-type]


def test_latent_spaces_trained_side_by_side_equal_those_trained_one_after_the_other(
    spec_data: Any, tmp_path: Path
) -> None:
    """Two keys trained at once (one in a child process) give the artifacts and trial values that
    one thread, one key after the other, gives: the same trials on any number of cores."""
    from autorl.latent import CVAERegistry
    from autorl.policy import usable_cores

    if usable_cores() < 2:
        pytest.skip("side by side needs two usable cores")

    values = {}
    for threads in (2, 1):
        data = spec_data(
            budget={"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 1, "n_trials": 3},
        )
        data["name"] = f"sides-{threads}"
        data["storage"] = {"url": f"sqlite:///{tmp_path / f'{threads}.db'}", "artifacts": str(tmp_path / f"a{threads}")}
        spec = parse_spec(data)
        study = _study(spec, sampler=optuna.samplers.RandomSampler(seed=0))
        for delta in (0.05, 0.5, 0.05):
            study.enqueue_trial({"delta": delta})
        lines: list[str] = []
        objective = Objective(spec, vectorization="sync", threads=threads, log=lines.append)
        try:
            optimize_batched(study, objective, n_trials=3, batch=3, log=lines.append)
        finally:
            objective.close()
        if threads == 2:
            beside = next(i for i, line in enumerate(lines) if "trained beside another" in line)
            first = next(i for i, line in enumerate(lines) if line.startswith(("trial 0: finished", "trial 0: pruned")))
            assert first < beside, lines  # trial 0 trained while the child trained trial 1's CVAE
            assert torch.get_num_threads() == 2  # the worker's threads, given back after the children
        trials = sorted(study.get_trials(), key=lambda t: t.number)
        with CVAERegistry(spec.storage_url, spec.artifacts_dir) as reg:
            weights = {t.user_attrs["cvae_key"]: reg.load(t.user_attrs["cvae_key"]).decoder_state for t in trials}
        values[threads] = ([t.value for t in trials], weights)
    assert values[2][0] == pytest.approx(values[1][0], abs=1e-6)
    assert values[2][1].keys() == values[1][1].keys() and len(values[1][1]) == 2
    for key, state in values[1][1].items():
        for name, tensor in state.items():
            assert torch.equal(values[2][1][key][name], tensor), (key, name)
