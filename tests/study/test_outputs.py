"""What a study leaves behind (autorl.study._outputs): kept policies, test seeds, export, retraining, notes.

The fast tests build studies with ``optuna`` directly (policy artifacts from a stand-in
learner that writes bytes); the ``slow`` one runs a tiny real study through
:class:`~autorl.study.Objective` on the conftest's tiny spec and goes keep → prune → test →
export → evaluate → retrain → annotate.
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
from autorl.errors import AutorlError, ConfigError, SpecError
from autorl.latent import InMemoryArtifactStore
from autorl.policy import EvaluationConfig, EvaluationResult, PolicyConfig, evaluate_checkpoint
from autorl.run import RunRecord
from autorl.study import Objective, StudySpec
from autorl.study import _outputs as outputs
from autorl.study._outputs import (
    KeepPolicies,
    PolicyPruner,
    annotate_registry,
    annotate_study,
    default_test_seeds,
    evaluate_on_seeds,
    export_trial,
    keep_policy,
    prune_policies,
    rebuild_run_spec,
    retrain_trial,
    summarize_tests,
    top_trials,
    validate_test_seeds,
)
from autorl.study._outputs import test_trials as run_tests


class FakeLearner:
    """Stands in for a PLASLearner where only ``save_d3`` is called."""

    def __init__(self, payload: bytes) -> None:
        self.payload = payload

    def save_d3(self, path: Path) -> None:
        Path(path).write_bytes(self.payload)


def _study(url: str, values: list[float | None], store: InMemoryArtifactStore, *, name: str = "s") -> optuna.Study:
    """A study whose trials end COMPLETE with ``values`` (None: PRUNED), each having kept a policy."""
    study = optuna.create_study(study_name=name, storage=url, direction="maximize")
    for i, v in enumerate(values):
        trial = study.ask()
        keep_policy(trial, FakeLearner(f"policy {i}".encode()), artifact_store=store, config=PolicyConfig())  # type: ignore[arg-type]
        if v is None:
            study.tell(trial, state=TrialState.PRUNED)
        else:
            study.tell(trial, v)
    return study


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path}/outputs.db"


# -- 1. policies kept ------------------------------------------------------------------------
def test_keep_policies_config_validates() -> None:
    assert KeepPolicies() == KeepPolicies(mode="top-k", k=5)
    assert not KeepPolicies(mode="none").keeps_any and KeepPolicies(mode="all").keeps_any
    with pytest.raises(ConfigError, match=r"^KeepPolicies.mode: must be one of"):
        KeepPolicies(mode="best")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^KeepPolicies.k: must be"):
        KeepPolicies(k=0)


def test_keep_policy_uploads_the_d3_as_a_trial_artifact(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0], store)
    t = study.trials[0]
    aid = t.user_attrs["policy_artifact_id"]
    assert store.open_reader(aid).read() == b"policy 0"
    assert t.user_attrs["policy_config"] == PolicyConfig().to_dict()
    meta = optuna.artifacts.get_all_artifact_meta(t, storage=compat.study_storage(study))
    assert [(m.artifact_id, m.filename) for m in meta] == [(aid, "trial-0-policy.d3")]  # on the dashboard's trial page


def test_prune_policies_keeps_the_top_k_and_records_why(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [0.5, 3.0, None, 2.0, 1.0, 2.0], store)
    ids = {t.number: t.user_attrs["policy_artifact_id"] for t in study.trials}
    removed = prune_policies(study, artifact_store=store, keep=KeepPolicies(k=3))
    assert sorted(removed) == [0, 2, 4]  # top 3: trials 1 (3.0), 3 (2.0, earlier), 5 (2.0)
    assert sorted(store.ids()) == sorted(ids[n] for n in (1, 3, 5))
    trials = {t.number: t for t in study.trials}  # the study's own cache sees the writes too
    assert trials[0].user_attrs["policy_artifact_removed"] == "left the top 3"
    assert trials[2].user_attrs["policy_artifact_removed"] == "trial ended PRUNED"
    assert "policy_artifact_removed" not in trials[1].user_attrs
    assert trials[0].system_attrs["artifacts:" + ids[0]] == "null"  # as optuna-dashboard's own delete leaves it
    assert prune_policies(study, artifact_store=store, keep=KeepPolicies(k=3)) == []  # idempotent
    trial = study.ask()  # a new best pushes trial 5 out
    keep_policy(trial, FakeLearner(b"new"), artifact_store=store)  # type: ignore[arg-type]
    study.tell(trial, 9.0)
    PolicyPruner(store, KeepPolicies(k=3))(study, study.trials[-1])
    assert outputs.fresh_trials(study)[5].user_attrs["policy_artifact_removed"] == "left the top 3"
    assert prune_policies(study, artifact_store=store, keep=KeepPolicies(mode="all")) == []
    assert sorted(prune_policies(study, artifact_store=store, keep=KeepPolicies(mode="none"))) == [1, 3, 6]
    assert store.ids() == []


def test_prune_policies_tolerates_an_artifact_removed_elsewhere(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0, 2.0], store)
    store.remove(study.trials[0].user_attrs["policy_artifact_id"])  # e.g. deleted on the dashboard
    assert prune_policies(study, artifact_store=store, keep=KeepPolicies(k=1)) == [0]


def test_policy_pruner_reports_instead_of_failing(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0, 2.0], store)
    seen: list[str] = []
    pruner = PolicyPruner(store, KeepPolicies(k=1), log=seen.append)
    compat.write_finished_trial_attr(study, study.trials[0], "policy_artifact_id", "../../etc/passwd")
    pruner(study, study.trials[-1])
    assert len(seen) == 1 and "invalid artifact id" in seen[0]


# -- 2. held-out test seeds --------------------------------------------------------------------
def test_default_test_seeds_are_disjoint_from_every_preset() -> None:
    seeds = default_test_seeds()
    assert seeds == tuple(range(100, 110))
    for n in (2, 10):  # smoke and cpu/paper presets, seed 0
        assert validate_test_seeds(EvaluationConfig(n_seeds=n), seeds) == seeds


def test_validate_test_seeds_errors_are_one_line_and_name_the_field() -> None:
    tuning = EvaluationConfig(n_seeds=10, seed=0)
    with pytest.raises(SpecError) as exc:
        validate_test_seeds(tuning, (5, 100))
    assert str(exc.value) == (
        "evaluation.test_seeds: must be disjoint from the tuning seeds 0…9, got 5, 100 (5 is a tuning seed)"
    )
    for bad, problem in (
        ((), "at least one"),
        ((100, 100), "distinct"),
        ((-1,), "integers ≥ 0"),
        ((True,), "integers"),
    ):
        with pytest.raises(SpecError, match=rf"^--seeds: must .*{problem}"):
            validate_test_seeds(tuning, bad, field="--seeds")
    assert validate_test_seeds(EvaluationConfig(n_seeds=2, seed=100), [0, 5]) == (0, 5)


def test_outputs_spec_test_seeds_default_and_checked(tiny_spec: StudySpec) -> None:
    assert outputs.spec_test_seeds(tiny_spec) == default_test_seeds()
    assert outputs.tuning_evaluation(tiny_spec).seeds == (0,)  # budget.eval_seeds = 1 from seed 0


def test_seed_runs_split_seeds_into_consecutive_runs() -> None:
    assert outputs._seed_runs([100, 101, 102, 7, 8, 50]) == [(100, 3), (7, 2), (50, 1)]


def test_evaluate_on_seeds_equals_one_protocol_per_run_of_seeds() -> None:
    def policy(x: np.ndarray) -> np.ndarray:
        return np.tanh(x[:, :4] * 3.0).astype(np.float32)

    sync: Any = {"vectorization": "sync"}
    merged = evaluate_on_seeds(policy, "FetchReachDense", (3, 4, 9), n_episodes=1, **sync)
    assert merged.seeds == (3, 4, 9) and merged.episode_rewards.shape == (3, 1)
    pair = evaluate_on_seeds(policy, "FetchReachDense", (3, 4), n_episodes=1, **sync)
    alone = evaluate_on_seeds(policy, "FetchReachDense", (9,), n_episodes=1, **sync)
    np.testing.assert_array_equal(merged.episode_rewards, np.concatenate([pair.episode_rewards, alone.episode_rewards]))
    from autorl.policy import evaluate_policy

    direct = evaluate_policy(
        policy, task="FetchReachDense", config=EvaluationConfig(n_seeds=2, n_episodes=1, seed=3, **sync)
    )
    np.testing.assert_array_equal(direct.episode_rewards, pair.episode_rewards)


def _tested(study: optuna.Study, number: int, mean: float, *, seeds: tuple[int, ...] = (100, 101)) -> None:
    t = outputs.fresh_trials(study)[number]
    for key, value in (
        ("test_reward_mean", mean),
        ("test_reward_std", 0.1),
        ("test_success_rate", 0.5),
        ("test_seeds", list(seeds)),
        ("test_episodes", 2),
    ):
        compat.write_finished_trial_attr(study, t, key, value)


def test_summarize_tests_pairs_tuning_and_test_scores(url: str) -> None:
    study = _study(url, [1.0, 3.0, 2.0, None], InMemoryArtifactStore())
    assert summarize_tests(study).rows == () and summarize_tests(study).best_on_test is None
    _tested(study, 1, 2.5)
    _tested(study, 2, 2.75)
    summary = summarize_tests(study)
    assert [(r.trial, r.rank) for r in summary.rows] == [(1, 1), (2, 2)]
    assert summary.rows[0].gap == pytest.approx(-0.5) and summary.rows[1].gap == pytest.approx(0.75)
    assert (summary.best_on_tuning, summary.best_on_test) == (1, 2)
    d = summary.to_dict()
    assert d["best_on_test"] == 2 and d["mean_gap"] == pytest.approx(0.125)
    json.dumps(d)


def test_test_trials_refuse_overlapping_seeds_and_missing_policies(url: str, tiny_spec: StudySpec) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0, 3.0, 2.0], store)
    with pytest.raises(SpecError, match=r"^--seeds: must be disjoint from the tuning seeds 0, got 0, 100"):
        run_tests(study, tiny_spec, seeds=(0, 100), artifact_store=store, seeds_field="--seeds")
    with pytest.raises(SpecError, match=r"^top_k: must be an integer ≥ 1"):
        run_tests(study, tiny_spec, top_k=0, artifact_store=store)
    prune_policies(study, artifact_store=store, keep=KeepPolicies(k=2))
    with pytest.raises(
        AutorlError,
        match=r"trial 0 \(rank 3 of the top 3\) has no kept policy \(left the top 2\); test fewer trials \(--top-k 2\)",
    ):
        run_tests(study, tiny_spec, top_k=3, artifact_store=store)
    empty = optuna.create_study(study_name="empty", storage=url, direction="maximize")
    with pytest.raises(AutorlError, match="no COMPLETE trial to test"):
        run_tests(empty, tiny_spec, artifact_store=store)


# -- rebuilding a trial's run, export's refusals -------------------------------------------------
def test_rebuild_run_spec_replays_the_trial(url: str, tiny_spec: StudySpec) -> None:
    study = optuna.create_study(study_name="r", storage=url, direction="maximize")
    objective = Objective(tiny_spec)
    trial = study.ask()
    latent, policy = objective.suggest(trial)
    expected = objective.run_spec(latent, policy)
    study.tell(trial, 1.0)
    frozen = study.trials[0]
    assert rebuild_run_spec(tiny_spec, frozen) == expected
    custom = PolicyConfig(actor_learning_rate=1e-4, batch_size=16, n_critics=3)  # a Python search space's config
    compat.write_finished_trial_attr(study, frozen, "policy_config", custom.to_dict())
    assert rebuild_run_spec(tiny_spec, study.trials[0]).policy == custom
    other = tiny_spec.with_overrides(
        latent={**tiny_spec.model_dump()["latent"], "delta": {"type": "categorical", "choices": [0.2]}}
    )
    with pytest.raises(SpecError, match=r"^trial 0: its params do not fit this spec's search space"):
        rebuild_run_spec(other, study.trials[0])


def test_export_refuses_bad_arguments_before_writing(url: str, tiny_spec: StudySpec, tmp_path: Path) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0, None], store)
    out = tmp_path / "out"
    with pytest.raises(SpecError, match=r"^give exactly one of --trial N or --best$"):
        export_trial(study, tiny_spec, out_dir=out, artifact_store=store)
    with pytest.raises(SpecError, match="give exactly one"):
        export_trial(study, tiny_spec, trial=0, best=True, out_dir=out, artifact_store=store)
    with pytest.raises(AutorlError, match="trial 1 is PRUNED; only COMPLETE trials"):
        export_trial(study, tiny_spec, trial=1, out_dir=out, artifact_store=store)
    with pytest.raises(AutorlError, match="has no trial 7"):
        export_trial(study, tiny_spec, trial=7, out_dir=out, artifact_store=store)
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(SpecError, match=r"is not empty; choose another directory or pass --force"):
        export_trial(study, tiny_spec, best=True, out_dir=out, artifact_store=store)
    (tmp_path / "file").write_text("x")
    with pytest.raises(SpecError, match="is a file"):
        export_trial(study, tiny_spec, best=True, out_dir=tmp_path / "file", artifact_store=store)
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_annotate_registry_without_a_registry_study(url: str) -> None:
    optuna.create_study(study_name="x", storage=url)
    assert annotate_registry(url) is None


# -- the whole path on a tiny real study ---------------------------------------------------------
class KeepingObjective(Objective):
    """The objective as the lead wires it: a COMPLETE trial keeps its policy (kept here too, to compare)."""

    learners: dict[int, Any]

    def account(self, trial: optuna.Trial, record: RunRecord, *, pruned_at: int | None) -> float:
        value = super().account(trial, record, pruned_at=pruned_at)
        keep_policy(trial, record.policy, artifact_store=self.registry.store, config=record.spec.policy)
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
        attrs = outputs.fresh_trials(study)[r.trial].user_attrs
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
    attrs = outputs.fresh_trials(study)[best.number].user_attrs
    assert attrs["retrain_rewards"] == retrained.rewards and attrs["retrain_ci_low"] == lo
    assert attrs["retrain_train_seeds"] == [1000, 1001]
    # annotate: metric name, CVAE artifact ids, the study note and the registry's
    note = annotate_study(study, storage_url=spec.storage_url, top_k=2)
    assert study.metric_names == ["eval_reward"]
    with CVAERegistry(spec.storage_url, None) as registry:
        for t in outputs.fresh_trials(study):
            assert t.user_attrs["cvae_artifact_id"] == registry.show(t.user_attrs["cvae_key"]).artifact_id
    assert optuna_dashboard.get_note(study) == note
    assert "CVAE trainings / reuses" in note and f"Best on the test seeds: **trial {summary.best_on_test}**" in note
    assert "left the top 2" not in note  # only the top 2 are listed, both kept
    reg_note = annotate_registry(spec.storage_url, spec.artifacts_dir)
    assert reg_note is not None and best.user_attrs["cvae_key"][:12] in reg_note
    assert f"{spec.name}#{best.number}/retrain-1000" in reg_note  # the registry records who used each CVAE


def _ids(store: Any) -> list[str]:
    root = compat.filesystem_store_root(store)
    assert root is not None
    return [p.name for p in root.iterdir()]


def test_retrain_refuses_bad_counts(url: str, tiny_spec: StudySpec) -> None:
    study = _study(url, [1.0], InMemoryArtifactStore())
    with pytest.raises(SpecError, match=r"^train_seeds: must be an integer ≥ 1, got 0"):
        retrain_trial(study, tiny_spec, trial=0, train_seeds=0)
    with pytest.raises(SpecError, match=r"^workers: must be at most"):
        retrain_trial(study, tiny_spec, trial=0, workers=1000)
    with pytest.raises(AutorlError, match="records no CVAE key"):
        retrain_trial(study, tiny_spec, trial=0)


def test_result_types_are_not_collected_by_pytest() -> None:
    assert outputs.TestResult.__test__ is False and outputs.TestSummary.__test__ is False
    assert run_tests.__test__ is False  # type: ignore[attr-defined]
    r = outputs.TestResult(
        trial=1,
        tuning_value=2.0,
        result=EvaluationResult(
            task="FetchReachDense",
            seeds=(100,),
            episode_rewards=np.array([[1.0, 2.0]]),
            episode_lengths=np.array([[50, 50]]),
            episode_success=np.array([[True, False]]),
        ),
    )
    assert r.gap == -0.5 and r.to_dict()["test_seeds"] == [100]
