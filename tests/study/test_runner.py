"""The runner (autorl.study._runner) on a tiny real study: user attrs, ledger, resume (the reaper: test_reaper.py)."""

from __future__ import annotations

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
