"""The runner (autorl.study._runner) on a tiny real study: user attrs, ledger, resume, orphan reaping."""

from __future__ import annotations

import optuna
from optuna.trial import TrialState

from autorl.study import StudySpec, compute_report, run_study


def test_study_runs_records_and_resumes(tiny_spec: StudySpec) -> None:
    study = run_study(tiny_spec, progress=False)
    trials = study.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED))
    assert len(trials) == 3
    assert [t.number for t in study.trials] == list(range(len(study.trials)))
    for t in trials:
        assert len(t.user_attrs["cvae_key"]) == 64
        assert t.user_attrs["subset_key"]
        assert isinstance(t.user_attrs["cvae_reused"], bool)
        assert set(t.params) == {"delta", "actor_learning_rate"}
    report = compute_report(tiny_spec.storage_url, "tiny")
    assert [r.trial_number for r in report.trials] == [t.number for t in trials]
    keys = {t.user_attrs["cvae_key"] for t in trials}
    totals = report.totals
    # every distinct latent key trained exactly once, every other use a reuse
    assert totals["cvae_trainings"] == len(keys)
    assert totals["cvae_reuses"] == 3 - len(keys)
    assert study.user_attrs["compute"]["cvae_trainings"] == len(keys)
    for r in report.trials:
        t = study.trials[r.trial_number]
        assert r.cvae_key == t.user_attrs["cvae_key"]
        assert r.cvae_reused == t.user_attrs["cvae_reused"]
        assert (r.cvae_seconds_saved > 0) == r.cvae_reused
    # resuming with the same budget runs nothing; a larger budget runs only the remainder
    again = run_study(tiny_spec, progress=False)
    assert len(again.trials) == 3
    more = run_study(tiny_spec, n_trials=4, progress=False)
    assert len(more.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED))) == 4


def test_reap_orphans_fails_and_requeues_a_trial_without_heartbeat(tiny_spec: StudySpec) -> None:
    import time

    from autorl._db import open_optuna_storage
    from autorl._optuna_compat import study_id
    from autorl.study import reap_orphans

    storage = open_optuna_storage(tiny_spec.storage_url, heartbeat=tiny_spec.storage.heartbeat)
    study = optuna.create_study(study_name="orphan", storage=storage, direction="maximize")
    # a worker that died between creating its trial and its first heartbeat leaves this behind
    trial_id = storage.create_new_trial(study_id(study))
    storage.set_trial_param(trial_id, "x", 0.5, optuna.distributions.FloatDistribution(0.0, 1.0))
    assert reap_orphans(study, grace_period=60.0) == []  # too young to call dead
    time.sleep(1.2)
    assert reap_orphans(study, grace_period=1.0) == [0]
    trials = study.get_trials()
    assert trials[0].state == TrialState.FAIL
    assert trials[1].state == TrialState.WAITING
    assert trials[1].system_attrs["fixed_params"] == {"x": 0.5}  # the retry re-uses its parameters
    assert trials[1].user_attrs["retried_from"] == 0
