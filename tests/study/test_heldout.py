"""Held-out test seeds (autorl.study.outputs._heldout): seeds, the protocol on any seeds, testing, the summary.

The fast tests build studies with ``optuna`` directly (see :mod:`tests.study.test_keep`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pytest

from autorl import _optuna_compat as compat
from autorl.errors import AutorlError, SpecError
from autorl.latent import InMemoryArtifactStore
from autorl.policy import EvaluationConfig, EvaluationResult
from autorl.study import StudySpec
from autorl.study.outputs import _heldout as heldout
from autorl.study.outputs._heldout import default_test_seeds, evaluate_on_seeds, summarize_tests, validate_test_seeds
from autorl.study.outputs._heldout import test_trials as run_tests
from autorl.study.outputs._keep import KeepPolicies, fresh_trials, prune_policies
from tests.study.test_keep import _study


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path}/outputs.db"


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
    assert heldout.spec_test_seeds(tiny_spec) == default_test_seeds()
    assert heldout.tuning_evaluation(tiny_spec).seeds == (0,)  # budget.eval_seeds = 1 from seed 0


def test_seed_runs_split_seeds_into_consecutive_runs() -> None:
    assert heldout._seed_runs([100, 101, 102, 7, 8, 50]) == [(100, 3), (7, 2), (50, 1)]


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
    t = fresh_trials(study)[number]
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
    with pytest.raises(AutorlError, match=r"no COMPLETE trial: .*nothing to test"):
        run_tests(empty, tiny_spec, artifact_store=store)


def test_result_types_are_not_collected_by_pytest() -> None:
    assert heldout.TestResult.__test__ is False and heldout.TestSummary.__test__ is False
    assert run_tests.__test__ is False  # type: ignore[attr-defined]
    r = heldout.TestResult(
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


def test_test_trials_rank_again_when_another_worker_removes_a_policy_mid_test(
    url: str, tiny_spec: StudySpec, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Another worker finishes a better trial while we test: its PolicyPruner removes the policy of
    the trial that left the top k, which our ranking still held. We rank again and test the new top."""
    from optuna.trial import TrialState

    from autorl.policy import PolicyConfig, _d3rlpy
    from autorl.study.outputs._keep import keep_policy
    from tests.study.test_keep import FakeLearner

    store = InMemoryArtifactStore()
    study = _study(url, [1.0, 3.0, 2.0], store)
    keep = KeepPolicies(k=2)
    prune_policies(study, artifact_store=store, keep=keep)  # trial 0 leaves: the top 2 are trials 1, 2
    loaded: list[bytes] = []

    class Acting:
        def predict(self, obs: np.ndarray) -> np.ndarray:
            return np.zeros((len(obs), 4), dtype=np.float32)

    def load_d3(path: Path) -> Acting:
        loaded.append(Path(path).read_bytes())
        if len(loaded) == 1:  # meanwhile, on another machine: trial 3 beats both, trial 2 leaves the top 2
            trial = study.ask()
            keep_policy(trial, FakeLearner(b"policy 3"), artifact_store=store, config=PolicyConfig())  # type: ignore[arg-type]
            study.tell(trial, 5.0)
            assert prune_policies(study, artifact_store=store, keep=keep) == [2]
        return Acting()

    monkeypatch.setattr(_d3rlpy, "load_d3", load_d3)
    results = run_tests(
        study, tiny_spec, top_k=2, seeds=(100,), n_episodes=1, artifact_store=store, vectorization="sync"
    )
    assert [r.trial for r in results] == [3, 1]  # the top 2 now, best first
    assert loaded == [b"policy 1", b"policy 3"]  # trial 1 tested once, trial 2 (gone) skipped
    by_number = {t.number: t for t in fresh_trials(study)}
    assert "test_reward_mean" in by_number[3].user_attrs and "test_reward_mean" in by_number[1].user_attrs
    assert "test_reward_mean" not in by_number[2].user_attrs
    assert by_number[3].state == TrialState.COMPLETE
    # a policy that vanished while its trial is still in the top k is an error, not a silent skip
    store.remove(by_number[3].user_attrs["policy_artifact_id"])
    with pytest.raises(AutorlError, match=r"^trial 3: its policy artifact .* cannot be read"):
        run_tests(study, tiny_spec, top_k=2, seeds=(100,), n_episodes=1, artifact_store=store, vectorization="sync")
