"""What a study leaves behind, end to end: keep → prune → test → export → evaluate → retrain → annotate.

The ``slow`` test runs a tiny real study through :class:`~autorl.study.Objective` on the
conftest's tiny spec and goes through every output module in turn (:mod:`autorl.study.outputs._keep`,
``_heldout``, ``_export``, ``_retrain``, ``_notes``); each module's own tests are in
``tests/study/test_<module>.py``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pytest
from optuna.trial import TrialState

from autorl import _optuna_compat as compat
from autorl.errors import AutorlError, SpecError
from autorl.policy import EvaluationConfig, evaluate_checkpoint
from autorl.run import RunRecord
from autorl.study import Objective, StudySpec
from autorl.study.outputs._export import export_trial
from autorl.study.outputs._heldout import evaluate_on_seeds, summarize_tests
from autorl.study.outputs._heldout import test_trials as run_tests
from autorl.study.outputs._keep import KeepPolicies, PolicyPruner, fresh_trials, top_trials
from autorl.study.outputs._notes import annotate_registry, annotate_study
from autorl.study.outputs._retrain import retrain_trial


# -- the whole path on a tiny real study ---------------------------------------------------------
class KeepingObjective(Objective):
    """The study's objective (a COMPLETE trial keeps its policy), also holding the learners to compare."""

    learners: dict[int, Any]

    def account(self, trial: optuna.Trial, record: RunRecord, *, pruned_at: int | None) -> float:
        value = super().account(trial, record, pruned_at=pruned_at)
        self.learners[trial.number] = record.policy
        return value


@pytest.mark.slow
def test_keep_prune_test_export_evaluate_retrain_annotate(tiny_spec: StudySpec, tmp_path: Path) -> None:
    import d3rlpy
    import optuna_dashboard

    from autorl.latent import CVAERegistry

    spec = tiny_spec
    study = optuna.create_study(study_name=spec.name, storage=spec.storage_url, direction="maximize")
    study.set_user_attr("dataset_fingerprint", "f" * 64)
    objective = KeepingObjective(spec, vectorization="sync")
    objective.learners = {}
    keep = KeepPolicies(k=2)
    store = objective.registry.store
    try:
        study.optimize(objective, n_trials=3, callbacks=[PolicyPruner(store, keep)])
    finally:
        objective.close()
    ranked = top_trials(study)
    assert [t.state for t in study.trials] == [TrialState.COMPLETE] * 3
    # prune: the third-ranked trial lost its policy, the top two kept theirs
    third = ranked[2]
    assert third.user_attrs["policy_artifact_removed"] == "left the top 2"
    assert third.user_attrs["policy_artifact_id"] not in set(_ids(store))
    # test: the top 2 on held-out seeds, from their downloaded .d3 policies
    seeds, sync = (100, 101), EvaluationConfig(n_seeds=2, n_episodes=2, seed=100, vectorization="sync")
    results = run_tests(study, spec, top_k=2, seeds=seeds, n_episodes=2, artifact_store=store, vectorization="sync")
    assert [r.trial for r in results] == [t.number for t in ranked[:2]]
    for r in results:
        live = evaluate_on_seeds(
            objective.learners[r.trial].predict, spec.task, seeds, n_episodes=2, vectorization="sync"
        )
        np.testing.assert_array_equal(r.result.episode_rewards, live.episode_rewards)  # the .d3 acts as the live policy
        attrs = fresh_trials(study)[r.trial].user_attrs
        assert attrs["test_reward_mean"] == r.reward_mean and attrs["test_seeds"] == [100, 101]
        assert attrs["test_episodes"] == 2 and attrs["test_success_rate"] == r.result.success_rate
    summary = summarize_tests(study)
    assert [row.trial for row in summary.rows] == [r.trial for r in results]
    # export --best, then evaluate the exported .d3 on the test seeds: the stored test score exactly
    out = export_trial(study, spec, best=True, out_dir=tmp_path / "export", artifact_store=store)
    assert sorted(p.name for p in out.iterdir()) == ["cvae.json", "cvae.pt", "model_card.json", "policy.d3"]
    card = json.loads((out / "model_card.json").read_text())
    best = ranked[0]
    assert card["trial"] == best.number and card["task"] == "FetchReachDense"
    assert card["cvae"]["key"] == best.user_attrs["cvae_key"]
    assert card["policy"]["config"] == best.user_attrs["policy_config"]
    assert card["dataset"]["fingerprint"] == "f" * 64
    assert card["scores"]["tuning"]["reward_mean"] == best.value
    assert card["scores"]["test"]["reward_mean"] == results[0].reward_mean
    assert set(card["versions"]) >= {"autorl", "torch", "d3rlpy"}
    again = evaluate_checkpoint(out / "policy.d3", evaluation=sync)
    assert again.reward_mean == card["scores"]["test"]["reward_mean"]
    assert again.task == "FetchReachDense"
    stock = d3rlpy.load_learnable(str(out / "policy.d3"))  # d3rlpy's own loader reads it too
    x = np.random.default_rng(0).normal(size=(5, 16)).astype(np.float32)
    np.testing.assert_allclose(np.clip(stock.predict(x), -1, 1), objective.learners[best.number].predict(x), atol=1e-6)
    import torch

    weights = torch.load(out / "cvae.pt", weights_only=True)
    with CVAERegistry(spec.storage_url, spec.artifacts_dir) as registry:
        artifact = registry.load(best.user_attrs["cvae_key"])
    for k, v in artifact.decoder_state.items():
        assert torch.equal(weights["decoder"][k], v)
    assert json.loads((out / "cvae.json").read_text())["key"] == artifact.key
    with pytest.raises(SpecError, match="is not empty"):
        export_trial(study, spec, best=True, out_dir=out, artifact_store=store)
    export_trial(study, spec, trial=ranked[1].number, out_dir=out, force=True, artifact_store=store)
    assert json.loads((out / "model_card.json").read_text())["trial"] == ranked[1].number
    with pytest.raises(AutorlError, match=r"has no kept policy \(removed: left the top 2\)"):
        export_trial(study, spec, trial=third.number, out_dir=tmp_path / "x", artifact_store=store)
    # retrain: the same CVAE from the registry, fresh training seeds, intervals on the test seeds
    retrained = retrain_trial(
        study, spec, trial=best.number, train_seeds=2, seeds=seeds, n_episodes=2, vectorization="sync"
    )
    assert [r.train_seed for r in retrained.runs] == [1000, 1001]
    assert all(r.cvae_reused and r.cvae_key == best.user_attrs["cvae_key"] for r in retrained.runs)
    assert retrained.study_value == best.value and retrained.study_test == results[0].reward_mean
    lo, hi = retrained.ci  # type: ignore[misc]
    assert lo <= retrained.mean <= hi
    attrs = fresh_trials(study)[best.number].user_attrs
    assert attrs["retrain_rewards"] == retrained.rewards and attrs["retrain_ci_low"] == lo
    assert attrs["retrain_train_seeds"] == [1000, 1001]
    # the same seeds as members of one batch: the same runs, so the same test scores
    batched = retrain_trial(
        study, spec, trial=best.number, train_seeds=2, batch=2, seeds=seeds, n_episodes=2, vectorization="sync"
    )
    assert [r.train_seed for r in batched.runs] == [1000, 1001] and all(r.cvae_reused for r in batched.runs)
    np.testing.assert_allclose(batched.rewards, retrained.rewards, rtol=1e-4, atol=1e-4)
    # annotate: metric name, CVAE artifact ids, the study note and the registry's
    note = annotate_study(study, storage_url=spec.storage_url, top_k=2)
    assert study.metric_names == ["eval_reward"]
    with CVAERegistry(spec.storage_url, None) as registry:
        for t in fresh_trials(study):
            assert t.user_attrs["cvae_artifact_id"] == registry.show(t.user_attrs["cvae_key"]).artifact_id
    assert optuna_dashboard.get_note(study) == note
    assert "CVAE trainings / reuses" in note
    assert f"Test score of the tuning-chosen trial: **trial {summary.best_on_tuning}**" in note
    assert "Best on the test seeds" not in note  # no pick by test score is offered
    assert "left the top 2" not in note  # only the top 2 are listed, both kept
    reg_note = annotate_registry(spec.storage_url, spec.artifacts_dir)
    assert reg_note is not None and best.user_attrs["cvae_key"][:12] in reg_note
    assert f"{spec.name}#{best.number}/retrain-1000" in reg_note  # the registry records who used each CVAE


def _ids(store: Any) -> list[str]:
    root = compat.filesystem_store_root(store)
    assert root is not None
    return [p.name for p in root.iterdir()]


@pytest.mark.slow
def test_run_study_keeps_policies_tests_the_top_trials_and_annotates(spec_data: Any) -> None:
    """The wiring: ``run_study`` keeps the top-k policies, tests them on held-out seeds, writes notes."""
    import optuna_dashboard

    from autorl.study import parse_spec, run_study, summarize_study

    spec = parse_spec(
        spec_data(
            budget={"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 4},
            evaluation={"test_seeds": [100, 101], "test_episodes": 2, "test_top_k": 2},
            storage={**spec_data()["storage"], "keep_policies": "top-k", "keep_top_k": 2},
        )
    )
    study = run_study(spec, progress=False)
    complete = [t for t in study.get_trials() if t.state == TrialState.COMPLETE]
    kept = [
        t for t in complete if t.user_attrs.get("policy_artifact_id") and "policy_artifact_removed" not in t.user_attrs
    ]
    assert len(kept) == min(2, len(complete))
    assert all("policy_config" in t.user_attrs for t in complete)
    tested = [t for t in complete if "test_reward_mean" in t.user_attrs]
    assert {t.number for t in tested} == {t.number for t in top_trials(study, 2)}
    assert all(t.user_attrs["test_seeds"] == [100, 101] for t in tested)
    summary = summarize_study(study, spec.storage_url).to_dict()
    assert summary["tests"]["best_on_test"] in {t.number for t in tested}
    assert study.metric_names == ["eval_reward"]
    note = optuna_dashboard.get_note(study)
    assert note.startswith(f"## autorl study {spec.name}") and "### Compute" in note
