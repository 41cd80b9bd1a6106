"""Retraining: a trial's exact run rerun with fresh training seeds, scored on the held-out seeds.

This module owns the check that a trial's score was not its training seed's luck:
:func:`retrain_trial` reruns a COMPLETE trial's exact :class:`~autorl.run.RunSpec`
(:func:`~autorl.study.outputs._export.rebuild_run_spec`) with fresh training seeds on the same registry
CVAE, evaluates each run on the held-out test seeds (:mod:`autorl.study.outputs._heldout`) and reports
mean ± 95 % CI (:class:`RetrainResult`, one :class:`RetrainRun` per seed).

Trial user attrs written here (a public contract, like those of the objective): ``retrain_*``
(:data:`~autorl.study.outputs._export.RETRAIN_ATTRS`), through
:func:`autorl._optuna_compat.write_finished_trial_attr`.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import optuna

from autorl.errors import AutorlError, SpecError
from autorl.latent import CVAEConfig, CVAERegistry
from autorl.policy import EvaluationResult
from autorl.run import RunSpec
from autorl.study._spec import StudySpec
from autorl.study.outputs._export import cvae_key_of, pick_trial, rebuild_run_spec, registry_for
from autorl.study.outputs._heldout import (
    DEFAULT_TEST_EPISODES,
    Vectorization,
    _positive,
    evaluate_on_seeds,
    spec_test_seeds,
    tuning_evaluation,
    validate_test_seeds,
)
from autorl.study.outputs._keep import write_trial_attrs

__all__ = [
    "RetrainResult",
    "RetrainRun",
    "retrain_trial",
]

RETRAIN_SEED_OFFSET = 1000
"""Retraining seed ``i`` is ``spec.seed + RETRAIN_SEED_OFFSET + i`` (never a study's own seed)."""


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class RetrainRun:
    """One retraining of a trial's run with a fresh training seed."""

    train_seed: int
    test: EvaluationResult
    """On the held-out seeds."""
    tuning: EvaluationResult | None
    """The run's own final evaluation (the study's tuning seeds)."""
    cvae_key: str | None
    cvae_reused: bool
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "train_seed": self.train_seed,
            "test_reward_mean": self.test.reward_mean,
            "test_reward_std": self.test.reward_std,
            "test_success_rate": self.test.success_rate,
            "tuning_reward_mean": None if self.tuning is None else self.tuning.reward_mean,
            "cvae_key": self.cvae_key,
            "cvae_reused": self.cvae_reused,
            "seconds": self.seconds,
        }


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class RetrainResult:
    """A trial's run retrained with fresh seeds: test rewards, their mean and 95 % t-interval."""

    study_name: str
    trial: int
    study_value: float
    """The score the study reported (tuning seeds, the study's training seed)."""
    study_test: float | None
    """The trial's own test score (``test_reward_mean``), when it was tested."""
    cvae_key: str
    runs: tuple[RetrainRun, ...]
    test_seeds: tuple[int, ...]
    n_episodes: int
    confidence: float = 0.95

    @property
    def rewards(self) -> list[float]:
        return [r.test.reward_mean for r in self.runs]

    @property
    def mean(self) -> float:
        return sum(self.rewards) / len(self.rewards)

    @property
    def ci(self) -> tuple[float, float] | None:
        """Student-t interval of the mean test reward (None for one training seed)."""
        from autorl.stats import t_interval

        return t_interval(self.rewards, self.confidence)

    def attrs(self) -> dict[str, Any]:
        """The ``retrain_*`` trial user attrs."""
        ci = self.ci
        return {
            "retrain_train_seeds": [r.train_seed for r in self.runs],
            "retrain_rewards": self.rewards,
            "retrain_success_rates": [r.test.success_rate for r in self.runs],
            "retrain_reward_mean": self.mean,
            "retrain_ci_low": None if ci is None else ci[0],
            "retrain_ci_high": None if ci is None else ci[1],
            "retrain_test_seeds": list(self.test_seeds),
            "retrain_episodes": self.n_episodes,
        }

    def to_dict(self) -> dict[str, Any]:
        ci = self.ci
        return {
            "study_name": self.study_name,
            "trial": self.trial,
            "study_value": self.study_value,
            "study_test": self.study_test,
            "cvae_key": self.cvae_key,
            "mean": self.mean,
            "ci": None if ci is None else list(ci),
            "confidence": self.confidence,
            "test_seeds": list(self.test_seeds),
            "n_episodes": self.n_episodes,
            "runs": [r.to_dict() for r in self.runs],
        }


def _retrain_one(
    run_spec: RunSpec,
    storage_url: str,
    artifacts: str,
    cache_dir: str,
    consumer: str,
    test_seeds: tuple[int, ...],
    n_episodes: int,
    vectorization: Vectorization,
) -> dict[str, Any]:
    """One retraining run and its test evaluation (top level: a worker process runs it)."""
    import time

    from autorl.run import run

    started = time.perf_counter()
    with CVAERegistry(storage=storage_url, artifacts=artifacts) as registry:
        record = run(run_spec, registry=registry, consumer=consumer, cache_dir=cache_dir)
    if record.policy is None:
        raise AutorlError(f"retraining seed {run_spec.seed}: {record.non_finite}")
    test = evaluate_on_seeds(
        record.policy.predict, run_spec.dataset.task, test_seeds, n_episodes=n_episodes, vectorization=vectorization
    )
    final = record.final_eval
    return {
        "train_seed": run_spec.seed,
        "test": test.to_dict(),
        "tuning": None if final is None else final.to_dict(),
        "cvae_key": record.cvae.key,
        "cvae_reused": record.cvae.reused,
        "seconds": time.perf_counter() - started,
    }


def _retrain_batched(
    specs: Sequence[RunSpec],
    storage_url: str,
    artifacts: str,
    cache_dir: str,
    consumers: Sequence[str],
    test_seeds: Sequence[int],
    n_episodes: int,
    vectorization: Vectorization,
    slots: int,
    log: Callable[[str], None],
) -> list[dict[str, Any]]:
    """The retraining runs as members of one batch (:class:`~autorl.run.BatchedRunner`, fp32), each
    tested on the held-out seeds as it finishes; what :func:`_retrain_one` returns, per seed."""
    import time

    from autorl.policy import PolicyEvaluator
    from autorl.run import BatchedRunner, DatasetCache, prepare_cvae

    datasets = DatasetCache()
    ref = specs[0].dataset
    dataset, fingerprint = datasets.get(ref), datasets.fingerprint(ref)
    evaluator = PolicyEvaluator(ref.task, specs[0].evaluation, members=slots)
    pending = list(zip(specs, consumers, strict=True))
    import torch

    docs: list[dict[str, Any]] = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as a single retraining run trains (run(num_threads=1))
    try:
        with CVAERegistry(storage=storage_url, artifacts=artifacts) as registry:
            runner = BatchedRunner(dataset, fingerprint=fingerprint, slots=slots, evaluator=evaluator)
            while pending or runner.live:
                while pending and runner.free_slots():
                    s, consumer = pending.pop(0)
                    cvae, distill = prepare_cvae(
                        s, dataset=dataset, registry=registry, consumer=consumer, cache_dir=cache_dir
                    )
                    runner.add(s, cvae, distill_seconds=distill)
                for _slot, record in runner.advance():
                    if record.policy is None:
                        raise AutorlError(f"retraining seed {record.spec.seed}: {record.non_finite}")
                    t = time.perf_counter()
                    test = evaluate_on_seeds(
                        record.policy.predict, ref.task, test_seeds, n_episodes=n_episodes, vectorization=vectorization
                    )
                    final = record.final_eval
                    docs.append(
                        {
                            "train_seed": record.spec.seed,
                            "test": test.to_dict(),
                            "tuning": None if final is None else final.to_dict(),
                            "cvae_key": record.cvae.key,
                            "cvae_reused": record.cvae.reused,
                            "seconds": record.wall_seconds + time.perf_counter() - t,
                        }
                    )
                    log(f"retrain seed {record.spec.seed}: test reward {docs[-1]['test']['reward_mean']:.3f}")
    finally:
        evaluator.close()
        torch.set_num_threads(threads)
    return sorted(docs, key=lambda d: int(d["train_seed"]))


def retrain_trial(
    study: optuna.Study,
    spec: StudySpec,
    *,
    trial: int,
    train_seeds: int = 5,
    workers: int = 1,
    batch: int = 1,
    seeds: Sequence[int] | None = None,
    n_episodes: int = DEFAULT_TEST_EPISODES,
    vectorization: Vectorization = "auto",
    log: Callable[[str], None] | None = None,
    seeds_field: str = "evaluation.test_seeds",
) -> RetrainResult:
    """Rerun a COMPLETE trial's exact run with ``train_seeds`` fresh training seeds.

    The :class:`~autorl.run.RunSpec` is rebuilt from the trial's params
    (:func:`~autorl.study.outputs._export.rebuild_run_spec`) with training seed ``spec.seed + 1000 + i``;
    its CVAE key must be the trial's ``cvae_key`` (checked before anything trains), so every run
    loads that CVAE from the registry. Each run is evaluated on the held-out seeds; the trial
    gets the ``retrain_*`` user attrs.
    ``workers`` > 1 runs the seeds in that many processes (evaluation then in a sync vector env);
    ``batch`` > 1 trains up to that many seeds at once as members of one batch in this process
    (:class:`~autorl.run.BatchedRunner`, fp32, as a batched study trains its trials), not with ``workers``.

    Raises:
        SpecError: bad counts, test seeds not disjoint from the tuning seeds, or params that do
            not fit the spec.
        AutorlError: no such COMPLETE trial, or the rebuilt run gives another CVAE key.
    """
    from autorl.study._checks import MAX_WORKERS

    _positive("train_seeds", train_seeds)
    _positive("n_episodes", n_episodes)
    if _positive("workers", workers) > MAX_WORKERS:
        raise SpecError(f"workers: must be at most {MAX_WORKERS}, got {workers}")
    if _positive("batch", batch) > 1 and workers > 1:
        raise SpecError(f"batch: {batch} seeds in one batch run in one process; drop workers ({workers}) or batch")
    say = log or (lambda _m: None)
    tuning = tuning_evaluation(spec)
    test_seeds = spec_test_seeds(spec) if seeds is None else validate_test_seeds(tuning, seeds, field=seeds_field)
    t = pick_trial(study, trial, False)
    stored_key = t.user_attrs.get("cvae_key")
    if not isinstance(stored_key, str):
        raise AutorlError(f"trial {trial} records no CVAE key; only decoupled autorl trials can be retrained")
    run_spec = rebuild_run_spec(spec, t)
    assert isinstance(run_spec.cvae, CVAEConfig)  # a study's runs are decoupled
    with registry_for(spec) as registry:
        key = cvae_key_of(spec, run_spec, registry)
    if key != stored_key:
        raise AutorlError(
            f"trial {trial}: its params rebuild CVAE key {key[:12]}, but the trial used {stored_key[:12]} "
            "(the spec or dataset changed since); pass the study's spec (--spec FILE)"
        )
    specs = [dataclasses.replace(run_spec, seed=spec.seed + RETRAIN_SEED_OFFSET + i) for i in range(train_seeds)]
    common = (spec.storage_url, str(spec.artifacts_dir), str(spec.cache_dir))
    vec: Vectorization = "sync" if workers > 1 else vectorization

    def args(s: RunSpec) -> tuple[Any, ...]:
        consumer = f"{study.study_name}#{trial}/retrain-{s.seed}"
        return (s, *common, consumer, test_seeds, n_episodes, vec)

    docs: list[dict[str, Any]] = []
    if batch > 1:
        consumers = [f"{study.study_name}#{trial}/retrain-{s.seed}" for s in specs]
        docs = _retrain_batched(specs, *common, consumers, test_seeds, n_episodes, vec, min(batch, len(specs)), say)
    elif workers == 1:
        for s in specs:
            docs.append(_retrain_one(*args(s)))
            say(f"retrain seed {s.seed}: test reward {docs[-1]['test']['reward_mean']:.3f}")
    else:
        ctx = mp.get_context("spawn" if os.name == "nt" else "forkserver")
        with ProcessPoolExecutor(max_workers=min(workers, len(specs)), mp_context=ctx) as pool:
            futures = [pool.submit(_retrain_one, *args(s)) for s in specs]
            for s, fut in zip(specs, futures, strict=True):
                docs.append(fut.result())
                say(f"retrain seed {s.seed}: test reward {docs[-1]['test']['reward_mean']:.3f}")
    runs = tuple(
        RetrainRun(
            train_seed=int(d["train_seed"]),
            test=EvaluationResult.from_dict(d["test"]),
            tuning=None if d["tuning"] is None else EvaluationResult.from_dict(d["tuning"]),
            cvae_key=d["cvae_key"],
            cvae_reused=bool(d["cvae_reused"]),
            seconds=float(d["seconds"]),
        )
        for d in docs
    )
    wrong = [r for r in runs if r.cvae_key != stored_key]
    if wrong:  # cannot happen after the key check, unless the registry changed under us
        raise AutorlError(f"trial {trial}: retraining seed {wrong[0].train_seed} used CVAE {wrong[0].cvae_key}")
    study_test = t.user_attrs.get("test_reward_mean")
    result = RetrainResult(
        study_name=study.study_name,
        trial=trial,
        study_value=float(t.value),  # type: ignore[arg-type]
        study_test=float(study_test) if isinstance(study_test, (int, float)) else None,
        cvae_key=stored_key,
        runs=runs,
        test_seeds=test_seeds,
        n_episodes=n_episodes,
    )
    write_trial_attrs(study, t, result.attrs())
    return result
