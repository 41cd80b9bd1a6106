"""Held-out test seeds: re-evaluating the best trials' kept policies on seeds Optuna never saw.

A trial's score is its mean reward on the *tuning* seeds (``seed … seed + eval_seeds − 1``),
the seeds Optuna selected on, so the best score is optimistic. This module owns the check:
:func:`test_trials` re-evaluates the top-k COMPLETE trials' kept policies
(:mod:`autorl.study.outputs._keep`) on seeds disjoint from the tuning seeds (:func:`validate_test_seeds`,
:func:`spec_test_seeds`, default :func:`default_test_seeds`: 100 … 109, 10 episodes each) with
the study's protocol (:func:`tuning_evaluation`, :func:`evaluate_on_seeds`), and
:func:`summarize_tests` sets tuning against test score (:class:`TestSummary`).

Trial user attrs written here (a public contract, like those of the objective):
``test_reward_mean``, ``test_reward_std``, ``test_success_rate``, ``test_seeds``,
``test_episodes`` (:data:`TEST_ATTRS`). A trial of several training seeds
(``budget.seeds_per_trial``) has every seed's kept policy tested: ``test_seed_rewards`` lists
each seed's test reward, ``test_reward_mean`` is them aggregated as the trial's value was
(``budget.seed_aggregate``), ``test_reward_std`` and ``test_success_rate`` are the seeds' means.
"""

# ruff: noqa: PT028
# (PT028 takes ``test_trials``, a library function named as the CLI command it backs, for a pytest test)
from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any, Literal

import optuna

from autorl.data import resolve_task
from autorl.errors import AutorlError, SpecError
from autorl.policy import EvaluationConfig, EvaluationResult, PolicyEvaluator
from autorl.study._spec import StudySpec, validate_test_seeds
from autorl.study._trials import tuning_evaluation
from autorl.study.outputs._keep import (
    POLICY_MEMBER_ATTR,
    POLICY_REMOVED_ATTR,
    artifact_store_for,
    kept_policy_id,
    load_kept_policy,
    no_complete_reason,
    seed_policy_ids,
    top_trials,
    write_trial_attrs,
)

if TYPE_CHECKING:
    from optuna.trial import FrozenTrial

    from autorl._optuna_compat import ArtifactStore

__all__ = [
    "TEST_ATTRS",
    "TestResult",
    "TestRow",
    "TestSummary",
    "default_test_seeds",
    "evaluate_kept_policy",
    "evaluate_on_seeds",
    "spec_test_seeds",
    "summarize_tests",
    "test_trials",
    "tuning_evaluation",
    "validate_test_seeds",
]

TEST_ATTRS = ("test_reward_mean", "test_reward_std", "test_success_rate", "test_seeds", "test_episodes")
"""Trial user attrs written by :func:`test_trials`."""
DEFAULT_TEST_SEED = 100
DEFAULT_N_TEST_SEEDS = 10
DEFAULT_TEST_EPISODES = 10

Vectorization = Literal["auto", "sync", "async"]


def default_test_seeds() -> tuple[int, ...]:
    """10 seeds from 100 (``100 … 109``): apart from every budget preset's tuning seeds."""
    return tuple(range(DEFAULT_TEST_SEED, DEFAULT_TEST_SEED + DEFAULT_N_TEST_SEEDS))


def spec_test_seeds(spec: StudySpec) -> tuple[int, ...]:
    """The spec's held-out seeds (``evaluation.test_seeds`` when the spec has that section), else
    :func:`default_test_seeds`; checked against the tuning seeds."""
    section = getattr(spec, "evaluation", None)
    seeds = getattr(section, "test_seeds", None)
    return validate_test_seeds(tuning_evaluation(spec), default_test_seeds() if seeds is None else tuple(seeds))


def _seed_runs(seeds: Sequence[int]) -> list[tuple[int, int]]:
    """``(first, count)`` of each run of consecutive seeds, in order (an EvaluationConfig is one run)."""
    runs: list[tuple[int, int]] = []
    for s in seeds:
        if runs and runs[-1][0] + runs[-1][1] == s:
            runs[-1] = (runs[-1][0], runs[-1][1] + 1)
        else:
            runs.append((s, 1))
    return runs


def _evaluation_configs(
    seeds: Sequence[int], n_episodes: int, vectorization: Vectorization, n_envs: int | None
) -> list[EvaluationConfig]:
    return [
        EvaluationConfig(n_seeds=n, n_episodes=n_episodes, seed=first, vectorization=vectorization, n_envs=n_envs)
        for first, n in _seed_runs(seeds)
    ]


def _merge(results: Sequence[EvaluationResult]) -> EvaluationResult:
    import numpy as np

    if len(results) == 1:
        return results[0]
    first = results[0]
    return EvaluationResult(
        task=first.task,
        seeds=tuple(s for r in results for s in r.seeds),
        episode_rewards=np.concatenate([r.episode_rewards for r in results]),
        episode_lengths=np.concatenate([r.episode_lengths for r in results]),
        episode_success=np.concatenate([r.episode_success for r in results]),
        seconds=sum(r.seconds for r in results),
        n_envs=first.n_envs,
        n_workers=first.n_workers,
        vectorization=first.vectorization,
    )


@contextlib.contextmanager
def _evaluators(
    task: str, seeds: Sequence[int], n_episodes: int, vectorization: Vectorization, n_envs: int | None
) -> Iterator[Callable[[Callable[[Any], Any]], EvaluationResult]]:
    """``evaluate(policy)`` over every seed (one vector env per run of consecutive seeds, reused)."""
    evs = [PolicyEvaluator(task, cfg) for cfg in _evaluation_configs(seeds, n_episodes, vectorization, n_envs)]
    try:
        yield lambda policy: _merge([ev.evaluate(policy) for ev in evs])
    finally:
        for ev in evs:
            ev.close()


def evaluate_on_seeds(
    policy: Callable[[Any], Any],
    task: str,
    seeds: Sequence[int],
    *,
    n_episodes: int = DEFAULT_TEST_EPISODES,
    vectorization: Vectorization = "auto",
    n_envs: int | None = None,
) -> EvaluationResult:
    """The evaluation protocol on any seeds: for consecutive seeds ``s … s+n−1`` exactly what
    ``autorl evaluate --eval-seed s --seeds n`` (same episodes, vectorisation and ``--n-envs``) computes."""
    with _evaluators(task, seeds, n_episodes, vectorization, n_envs) as evaluate:
        return evaluate(policy)


def evaluate_kept_policy(
    trial: optuna.trial.FrozenTrial,
    *,
    task: str,
    seeds: Sequence[int],
    artifact_store: ArtifactStore | str | os.PathLike[str],
    n_episodes: int = DEFAULT_TEST_EPISODES,
    vectorization: Vectorization = "auto",
    n_envs: int | None = None,
) -> EvaluationResult:
    """A trial's kept policy (:func:`~autorl.study.outputs.load_kept_policy`) evaluated on ``seeds`` ×
    ``n_episodes`` with the study's protocol (:func:`evaluate_on_seeds`); nothing is written to the trial.

    Raises:
        AutorlError: the trial kept no policy (never kept, or removed).
    """
    learner = load_kept_policy(trial, artifact_store=artifact_store)
    return evaluate_on_seeds(
        learner.predict, task, seeds, n_episodes=n_episodes, vectorization=vectorization, n_envs=n_envs
    )


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class TestResult:
    """One trial re-evaluated on the held-out seeds."""

    __test__ = False  # not a pytest test class

    trial: int
    tuning_value: float
    """The score the study reported (mean reward on the tuning seeds)."""
    result: EvaluationResult
    """Every test episode (of a trial of several training seeds: its kept policy's, the best-tuned seed)."""
    seed_results: tuple[EvaluationResult | None, ...] = ()
    """A trial of several training seeds: each seed's policy on the test seeds (``None``: that seed failed)."""
    how: Literal["mean", "median", "iqm"] = "mean"
    """How the seeds' test rewards are aggregated (the study's ``budget.seed_aggregate``)."""

    @property
    def _tested(self) -> list[EvaluationResult]:
        return [r for r in self.seed_results if r is not None] or [self.result]

    @property
    def reward_mean(self) -> float:
        """The test reward: of several seeds, their test rewards aggregated as the trial's value was."""
        from autorl.study._trials import aggregate

        if not self.seed_results:
            return self.result.reward_mean
        return float(aggregate([r.reward_mean for r in self._tested], self.how))

    @property
    def gap(self) -> float:
        """Test score − tuning score (negative: the tuning score was optimistic)."""
        return self.reward_mean - self.tuning_value

    def to_dict(self) -> dict[str, Any]:
        import numpy as np

        r = self.result
        tested = self._tested
        d = {
            "trial": self.trial,
            "tuning_value": self.tuning_value,
            "test_reward_mean": self.reward_mean,
            "test_reward_std": float(np.mean([t.reward_std for t in tested])),
            "test_success_rate": float(np.mean([t.success_rate for t in tested])),
            "test_seeds": list(r.seeds),
            "test_episodes": r.n_episodes,
            "gap": self.gap,
        }
        if self.seed_results:
            d["test_seed_rewards"] = [None if t is None else t.reward_mean for t in self.seed_results]
        return d


def _positive(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SpecError(f"{name}: must be an integer ≥ 1, got {value!r}")
    return value


def test_trials(
    study: optuna.Study,
    spec: StudySpec,
    *,
    top_k: int = 5,
    seeds: Sequence[int] | None = None,
    n_episodes: int = DEFAULT_TEST_EPISODES,
    artifact_store: ArtifactStore | str | os.PathLike[str] | None = None,
    progress: bool = False,
    vectorization: Vectorization = "auto",
    n_envs: int | None = None,
    seeds_field: str = "evaluation.test_seeds",
) -> list[TestResult]:
    """Re-evaluate the top-k COMPLETE trials' kept policies on held-out seeds.

    The protocol is the study's (Appendix A.3: per-seed means, mean ± std over seeds) on
    ``seeds`` (default :func:`spec_test_seeds`) × ``n_episodes``. Each trial gets the user attrs
    ``test_reward_mean``, ``test_reward_std``, ``test_success_rate``, ``test_seeds`` and
    ``test_episodes`` (written although it has finished).

    Raises:
        SpecError: bad ``top_k``/``n_episodes``, or seeds that are not disjoint from the tuning seeds.
        AutorlError: no COMPLETE trial, or one of the top k has no kept policy.
    """
    _positive("top_k", top_k)
    _positive("n_episodes", n_episodes)
    tuning = tuning_evaluation(spec)
    test_seeds = spec_test_seeds(spec) if seeds is None else validate_test_seeds(tuning, seeds, field=seeds_field)
    store = artifact_store_for(artifact_store, spec)
    nothing = no_complete_reason(study)
    if nothing is not None:  # before any bar or evaluator starts
        raise AutorlError(f"{nothing}: nothing to test")
    has_success = resolve_task(spec.task).goal_layout is not None
    tested: dict[int, TestResult] = {}
    bar: Any = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=top_k, desc="testing", unit="trial")
    try:
        with _evaluators(spec.task, test_seeds, n_episodes, vectorization, n_envs) as evaluate:
            # Other workers may still be finishing trials: one that enters the top k pushes a
            # policy out, and that worker's PolicyPruner removes it, maybe while we read it. A
            # policy gone because its trial left the top k means our ranking is stale: rank again
            # and test who is in the top k now (each trial is tested once).
            while True:
                top = _top_with_policies(study, top_k)
                if bar is not None:
                    bar.total = len(top)
                    bar.refresh()
                stale = False
                for t in top:
                    if t.number in tested:
                        continue
                    ids = seed_policy_ids(t)
                    members = range(len(ids)) if len(ids) > 1 else [None]  # several seeds: each one's policy
                    try:
                        learners = [
                            None
                            if m is not None and ids[m] is None
                            else load_kept_policy(t, artifact_store=store, member=m)
                            for m in members
                        ]
                    except AutorlError:
                        if t.number not in {u.number for u in top_trials(study, top_k)}:
                            stale = True
                            break
                        raise
                    results = [None if learner is None else evaluate(learner.predict) for learner in learners]
                    best = t.user_attrs.get(POLICY_MEMBER_ATTR, 0) if len(results) > 1 else 0
                    result = results[best] if isinstance(best, int) and results[best] is not None else None
                    result = result or next(r for r in results if r is not None)
                    row = TestResult(
                        trial=t.number,
                        tuning_value=float(t.value),  # type: ignore[arg-type]
                        result=result,
                        seed_results=tuple(results) if len(results) > 1 else (),
                        how=spec.budget.seed_aggregate,
                    )
                    d = row.to_dict()
                    if not has_success:  # e.g. Hopper: no success to report, not a success rate of 0
                        d["test_success_rate"] = None
                    write_trial_attrs(study, t, {k: d[k] for k in (*TEST_ATTRS, "test_seed_rewards") if k in d})
                    tested[t.number] = row
                    if bar is not None:
                        bar.update(1)
                if not stale:
                    return [tested[t.number] for t in top]
    finally:
        if bar is not None:
            bar.close()


def _top_with_policies(study: optuna.Study, top_k: int) -> list[FrozenTrial]:
    """The top-k COMPLETE trials, each with a kept policy (else the one-line error naming the fix)."""
    top = top_trials(study, top_k)
    if not top:
        raise AutorlError(f"{no_complete_reason(study)}: nothing to test")
    missing = [i for i, t in enumerate(top) if kept_policy_id(t) is None]
    if missing:
        first = top[missing[0]]
        why = first.user_attrs.get(POLICY_REMOVED_ATTR) or "never kept"
        fix = f"test fewer trials (--top-k {missing[0]})" if missing[0] else "rerun the study keeping policies"
        raise AutorlError(
            f"trial {first.number} (rank {missing[0] + 1} of the top {top_k}) has no kept policy ({why}); "
            f"{fix}, or keep more policies (keep_policies)"
        )
    return top


test_trials.__test__ = False  # type: ignore[attr-defined]  # a library function, not a pytest test


@dataclasses.dataclass(frozen=True, kw_only=True)
class TestRow:
    """One tested trial: its tuning score next to its held-out test score."""

    __test__ = False

    trial: int
    rank: int
    """1 = the study's best by tuning score."""
    tuning_value: float
    test_reward_mean: float
    test_reward_std: float
    test_success_rate: float | None
    test_seeds: tuple[int, ...]

    @property
    def gap(self) -> float:
        return self.test_reward_mean - self.tuning_value

    def to_dict(self) -> dict[str, Any]:
        return {
            "trial": self.trial,
            "rank": self.rank,
            "tuning_value": self.tuning_value,
            "test_reward_mean": self.test_reward_mean,
            "test_reward_std": self.test_reward_std,
            "test_success_rate": self.test_success_rate,
            "test_seeds": list(self.test_seeds),
            "gap": self.gap,
        }


@dataclasses.dataclass(frozen=True, kw_only=True)
class TestSummary:
    """Tuning vs test score of every tested trial (best tuning score first)."""

    __test__ = False

    study_name: str
    rows: tuple[TestRow, ...]

    @property
    def best_on_test(self) -> int | None:
        """The trial with the best test score (ties: the better tuning rank)."""
        if not self.rows:
            return None
        return max(self.rows, key=lambda r: (r.test_reward_mean, -r.rank)).trial

    @property
    def best_on_tuning(self) -> int | None:
        """The best-ranked tested trial."""
        return min(self.rows, key=lambda r: r.rank).trial if self.rows else None

    def to_dict(self) -> dict[str, Any]:
        gaps = [r.gap for r in self.rows]
        return {
            "study_name": self.study_name,
            "trials": [r.to_dict() for r in self.rows],
            "best_on_tuning": self.best_on_tuning,
            "best_on_test": self.best_on_test,
            "mean_gap": sum(gaps) / len(gaps) if gaps else None,
        }


def summarize_tests(study: optuna.Study) -> TestSummary:
    """Every COMPLETE trial with test attrs: tuning score, test score, gap; the best on test seeds."""
    rows = []
    for rank, t in enumerate(top_trials(study), start=1):
        a = t.user_attrs
        if not isinstance(a.get("test_reward_mean"), (int, float)):
            continue
        rate = a.get("test_success_rate")
        rows.append(
            TestRow(
                trial=t.number,
                rank=rank,
                tuning_value=float(t.value),  # type: ignore[arg-type]
                test_reward_mean=float(a["test_reward_mean"]),
                test_reward_std=float(a.get("test_reward_std") or 0.0),
                test_success_rate=None if rate is None else float(rate),
                test_seeds=tuple(int(s) for s in a.get("test_seeds") or ()),
            )
        )
    return TestSummary(study_name=study.study_name, rows=tuple(rows))
