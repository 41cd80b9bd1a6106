"""What a study leaves behind: kept policies, held-out test scores, exports, retraining, notes.

A trial's score is its mean reward on the *tuning* seeds (``seed … seed + eval_seeds − 1``), the
seeds Optuna selected on, so the best score is optimistic. This module keeps what is needed to
check it and to use the result:

1. **Policies kept** — :func:`keep_policy` uploads a COMPLETE trial's trained PLAS (d3rlpy's
   ``.d3``) as an Optuna artifact of the trial (optuna-dashboard lists it on the trial page) and
   records ``policy_artifact_id`` and ``policy_config``; :func:`prune_policies` (or the
   :class:`PolicyPruner` callback) removes the policies of trials that left the top k
   (:class:`KeepPolicies`), and of trials that ended PRUNED or FAIL. PRUNED trials keep
   nothing: the objective calls :func:`keep_policy` only on its COMPLETE path.
2. **Held-out test seeds** — :func:`test_trials` re-evaluates the top-k COMPLETE trials' kept
   policies on seeds disjoint from the tuning seeds (:func:`validate_test_seeds`, default
   :func:`default_test_seeds`: 100 … 109, 10 episodes each); :func:`summarize_tests` sets tuning
   against test score.
3. **Export** — :func:`export_trial` writes a trial's ``policy.d3`` (``d3rlpy.load_learnable``
   and ``autorl evaluate`` read it), its CVAE weights and a ``model_card.json``.
4. **Retraining** — :func:`retrain_trial` reruns a trial's exact :class:`~autorl.run.RunSpec`
   with fresh training seeds on the same registry CVAE and reports mean ± 95 % CI on the test seeds.
5. **Dashboard** — :func:`annotate_study` (metric name, CVAE artifact ids, a summary note) and
   :func:`annotate_registry` (a note on the registry study listing its CVAEs).

Trial user attrs written here (a public contract, like those of the objective): ``policy_artifact_id``,
``policy_config``, ``policy_artifact_removed``, ``cvae_artifact_id``, ``test_reward_mean``,
``test_reward_std``, ``test_success_rate``, ``test_seeds``, ``test_episodes``, ``retrain_*``
(:data:`RETRAIN_ATTRS`). Attrs of finished trials go through
:func:`autorl._optuna_compat.write_finished_trial_attr` (Optuna refuses them otherwise), and
every reader here reads the trials fresh from the database (another process may have written).
"""

# ruff: noqa: PT028
# (PT028 takes ``test_trials``, a library function named as the CLI command it backs, for a pytest test)
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import multiprocessing as mp
import os
import tempfile
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import optuna
from optuna.trial import FrozenTrial, TrialState

from autorl._fs import atomic_write_bytes, atomic_write_text
from autorl._optuna_compat import rdb_storage, study_id, write_finished_trial_attr
from autorl._validate import choice, number
from autorl.errors import AutorlError, ConfigError, SpecError
from autorl.latent import CVAEConfig, CVAERegistry, resolve_artifact_store
from autorl.policy import EvaluationConfig, EvaluationResult, PLASLearner, PolicyConfig, PolicyEvaluator
from autorl.run import RunSpec
from autorl.study._spec import StudySpec

if TYPE_CHECKING:
    from autorl._optuna_compat import ArtifactStore

__all__ = [
    "CVAE_ARTIFACT_ATTR",
    "METRIC_NAME",
    "POLICY_ARTIFACT_ATTR",
    "POLICY_CONFIG_ATTR",
    "POLICY_REMOVED_ATTR",
    "RETRAIN_ATTRS",
    "TEST_ATTRS",
    "KeepPolicies",
    "PolicyPruner",
    "RetrainResult",
    "RetrainRun",
    "TestResult",
    "TestRow",
    "TestSummary",
    "annotate_registry",
    "annotate_study",
    "default_test_seeds",
    "evaluate_on_seeds",
    "export_trial",
    "fresh_trials",
    "keep_policy",
    "load_kept_policy",
    "prune_policies",
    "rebuild_run_spec",
    "retrain_trial",
    "spec_test_seeds",
    "summarize_tests",
    "test_trials",
    "top_trials",
    "tuning_evaluation",
    "validate_test_seeds",
]

POLICY_ARTIFACT_ATTR = "policy_artifact_id"
"""Trial user attr: the Optuna artifact id of the trial's kept ``.d3`` policy."""
POLICY_CONFIG_ATTR = "policy_config"
"""Trial user attr: the trial's resolved :class:`PolicyConfig` (``to_dict()``)."""
POLICY_REMOVED_ATTR = "policy_artifact_removed"
"""Trial user attr: why its kept policy was removed (e.g. ``left the top 5``)."""
CVAE_ARTIFACT_ATTR = "cvae_artifact_id"
"""Trial user attr: the Optuna artifact id of the trial's CVAE payload (in the registry study)."""
TEST_ATTRS = ("test_reward_mean", "test_reward_std", "test_success_rate", "test_seeds", "test_episodes")
"""Trial user attrs written by :func:`test_trials`."""
RETRAIN_ATTRS = (
    "retrain_train_seeds",
    "retrain_rewards",
    "retrain_success_rates",
    "retrain_reward_mean",
    "retrain_ci_low",
    "retrain_ci_high",
    "retrain_test_seeds",
    "retrain_episodes",
)
"""Trial user attrs written by :func:`retrain_trial` (rewards: mean test reward per training seed)."""
METRIC_NAME = "eval_reward"
"""The study's objective as optuna-dashboard names it."""

DEFAULT_TEST_SEED = 100
DEFAULT_N_TEST_SEEDS = 10
DEFAULT_TEST_EPISODES = 10
RETRAIN_SEED_OFFSET = 1000
"""Retraining seed ``i`` is ``spec.seed + RETRAIN_SEED_OFFSET + i`` (never a study's own seed)."""
MODEL_CARD_SCHEMA = 1

Vectorization = Literal["auto", "sync", "async"]


# -- trials, read fresh ----------------------------------------------------------------------
def fresh_trials(study: optuna.Study, *, states: Sequence[TrialState] | None = None) -> list[FrozenTrial]:
    """The study's trials read from the database now (not from the study's trial cache, which
    never re-reads a finished trial: another process may have written its attrs since)."""
    trials = rdb_storage(study).get_all_trials(study_id(study), deepcopy=False)
    return [t for t in trials if states is None or t.state in states]


def _sign(study: optuna.Study) -> float:
    return -1.0 if study.direction == optuna.study.StudyDirection.MAXIMIZE else 1.0


def top_trials(study: optuna.Study, k: int | None = None) -> list[FrozenTrial]:
    """COMPLETE trials best first (ties: the earlier trial first); the first ``k`` (None: all)."""
    sign = _sign(study)
    ranked = sorted(
        (t for t in fresh_trials(study, states=(TrialState.COMPLETE,)) if t.value is not None),
        key=lambda t: (sign * float(t.value), t.number),  # type: ignore[arg-type]
    )
    return ranked if k is None else ranked[:k]


def _trial(study: optuna.Study, number: int) -> FrozenTrial:
    for t in fresh_trials(study):
        if t.number == number:
            return t
    raise AutorlError(f"study {study.study_name!r} has no trial {number}")


def _write(study: optuna.Study, trial: FrozenTrial, attrs: dict[str, Any]) -> None:
    for key, value in attrs.items():
        write_finished_trial_attr(study, trial, key, value)


def _store(artifact_store: ArtifactStore | str | os.PathLike[str] | None, spec: StudySpec | None) -> ArtifactStore:
    if artifact_store is None:
        if spec is None:
            raise AutorlError("an artifact store is needed (--artifacts)")
        artifact_store = spec.artifacts_dir
    return resolve_artifact_store(artifact_store)


# -- 1. policies kept ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class KeepPolicies:
    """Which trials' trained policies a study keeps as artifacts.

    ``all``: every COMPLETE trial's; ``top-k``: those of the ``k`` best COMPLETE trials (a trial
    that leaves the top k loses its policy); ``none``: no policy is kept. PRUNED and FAILED
    trials never keep one.
    """

    mode: Literal["all", "top-k", "none"] = "top-k"
    k: int = 5

    def __post_init__(self) -> None:
        choice("KeepPolicies", "mode", self.mode, ("all", "top-k", "none"))
        number("KeepPolicies", "k", self.k, integer=True, ge=1)

    @property
    def keeps_any(self) -> bool:
        """Whether :func:`keep_policy` should be called at all."""
        return self.mode != "none"

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "k": self.k}


def keep_policy(
    trial: optuna.Trial,
    learner: PLASLearner,
    *,
    artifact_store: ArtifactStore | str | os.PathLike[str],
    config: PolicyConfig | None = None,
) -> str:
    """Upload a running trial's trained policy (``.d3``) as an artifact of the trial.

    Call it for a trial that completes (the objective's COMPLETE path, before returning its
    value), never for a pruned one. Sets the user attrs ``policy_artifact_id`` and, with
    ``config``, ``policy_config`` (the full :meth:`PolicyConfig.to_dict`, which export and
    retraining read back).

    Returns:
        The artifact id.
    """
    from optuna.artifacts import upload_artifact

    store = resolve_artifact_store(artifact_store)
    with tempfile.TemporaryDirectory(prefix="autorl-policy-") as tmp:
        path = Path(tmp) / f"trial-{trial.number}-policy.d3"
        learner.save_d3(path)
        artifact_id = str(
            upload_artifact(
                artifact_store=store,
                file_path=str(path),
                study_or_trial=trial,
                mimetype="application/octet-stream",
            )
        )
    trial.set_user_attr(POLICY_ARTIFACT_ATTR, artifact_id)
    if config is not None:
        trial.set_user_attr(POLICY_CONFIG_ATTR, config.to_dict())
    return artifact_id


def _kept(trial: FrozenTrial) -> str | None:
    """The trial's kept policy artifact id (None: never kept, or removed)."""
    aid = trial.user_attrs.get(POLICY_ARTIFACT_ATTR)
    if not isinstance(aid, str) or POLICY_REMOVED_ATTR in trial.user_attrs:
        return None
    return aid


def prune_policies(
    study: optuna.Study, *, artifact_store: ArtifactStore | str | os.PathLike[str], keep: KeepPolicies
) -> list[int]:
    """Remove the kept policies that ``keep`` no longer allows; returns those trials' numbers.

    ``top-k``: COMPLETE trials ranked below ``k`` (by value, the study's direction; ties keep
    the earlier trial); ``none``: every COMPLETE trial's; any mode: trials that ended PRUNED or
    FAIL. Each removed policy's bytes leave the store (``artifact_store.remove``), its trial gets
    ``policy_artifact_removed`` (``left the top 5``) and its artifact entry is cleared the way
    optuna-dashboard's delete clears it (so the trial page stops listing it). Idempotent, and
    safe to run from several workers at once. Call it after a trial finishes (the
    :class:`PolicyPruner` callback of ``study.optimize``).
    """
    from optuna.artifacts.exceptions import ArtifactNotFound

    from autorl._optuna_compat import ARTIFACTS_ATTR_PREFIX
    from autorl.latent._store import validate_artifact_id

    store = resolve_artifact_store(artifact_store)
    trials = fresh_trials(study)
    reasons: dict[int, str] = {}
    if keep.mode != "all":
        k = keep.k if keep.mode == "top-k" else 0
        for t in top_trials(study)[k:]:
            reasons[t.number] = f"left the top {k}" if k else "policies are not kept (keep_policies: none)"
    for t in trials:
        if t.state in (TrialState.PRUNED, TrialState.FAIL):
            reasons[t.number] = f"trial ended {t.state.name}"
    removed: list[int] = []
    for t in trials:
        aid = _kept(t)
        if t.number not in reasons or aid is None:
            continue
        with contextlib.suppress(ArtifactNotFound):  # removed already (another worker, a dashboard user)
            store.remove(validate_artifact_id(aid))
        # optuna-dashboard's own delete writes this value (the JSON text "null"); its trial page then omits it
        write_finished_trial_attr(study, t, ARTIFACTS_ATTR_PREFIX + aid, json.dumps(None), system=True)
        write_finished_trial_attr(study, t, POLICY_REMOVED_ATTR, reasons[t.number])
        removed.append(t.number)
    return removed


class PolicyPruner:
    """``study.optimize(..., callbacks=[PolicyPruner(store, keep)])``: :func:`prune_policies`
    after each finished trial (a storage error is reported on ``log``, never fails the study)."""

    def __init__(
        self,
        artifact_store: ArtifactStore | str | os.PathLike[str],
        keep: KeepPolicies,
        *,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.store = resolve_artifact_store(artifact_store)
        self.keep = keep
        self.log = log or (lambda _m: None)

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        try:
            removed = prune_policies(study, artifact_store=self.store, keep=self.keep)
        except Exception as exc:  # a blip must not stop the study; the next trial prunes again
            self.log(f"keeping policies: {type(exc).__name__}: {exc}")
            return
        if removed:
            self.log(f"policies removed: trials {', '.join(map(str, removed))}")


def load_kept_policy(trial: FrozenTrial, *, artifact_store: ArtifactStore | str | os.PathLike[str]) -> PLASLearner:
    """Download a trial's kept ``.d3`` (``optuna.artifacts.download_artifact``) and rebuild its PLAS.

    Raises:
        AutorlError: the trial kept no policy, or it was removed.
    """
    from optuna.artifacts import download_artifact

    from autorl.latent._store import validate_artifact_id
    from autorl.policy._d3rlpy import load_d3

    aid = _kept(trial)
    if aid is None:
        why = trial.user_attrs.get(POLICY_REMOVED_ATTR)
        raise AutorlError(
            f"trial {trial.number} has no kept policy"
            + (f" (removed: {why})" if why else " (it was not kept: keep_policies, or a PRUNED trial)")
        )
    store = resolve_artifact_store(artifact_store)
    with tempfile.TemporaryDirectory(prefix="autorl-policy-") as tmp:
        path = Path(tmp) / "policy.d3"
        try:
            download_artifact(artifact_store=store, file_path=str(path), artifact_id=validate_artifact_id(aid))
        except Exception as exc:
            raise AutorlError(f"trial {trial.number}: its policy artifact {aid} cannot be read ({exc})") from None
        return load_d3(path)


# -- 2. held-out test seeds --------------------------------------------------------------------
def default_test_seeds() -> tuple[int, ...]:
    """10 seeds from 100 (``100 … 109``): apart from every budget preset's tuning seeds."""
    return tuple(range(DEFAULT_TEST_SEED, DEFAULT_TEST_SEED + DEFAULT_N_TEST_SEEDS))


def validate_test_seeds(
    tuning: EvaluationConfig, test_seeds: Sequence[int], *, field: str = "evaluation.test_seeds"
) -> tuple[int, ...]:
    """``test_seeds`` as a tuple, checked: non-empty, distinct integers ≥ 0, none a tuning seed.

    Raises:
        SpecError: one line naming ``field``, e.g. ``evaluation.test_seeds: must be disjoint
            from the tuning seeds 0…9, got 5, 100 (5 is a tuning seed)``.
    """
    seeds = tuple(test_seeds)
    if not seeds:
        raise SpecError(f"{field}: must name at least one seed")
    bad = [s for s in seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
    if bad:
        raise SpecError(f"{field}: must be integers ≥ 0, got {', '.join(map(repr, bad))}")
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise SpecError(f"{field}: must be distinct, got {', '.join(map(str, dup))} more than once")
    shared = sorted(set(seeds) & set(tuning.seeds))
    if shared:
        lo, hi = tuning.seeds[0], tuning.seeds[-1]
        tuned = f"{lo}…{hi}" if hi != lo else str(lo)
        raise SpecError(
            f"{field}: must be disjoint from the tuning seeds {tuned}, got {', '.join(map(str, seeds))} "
            f"({', '.join(map(str, shared))} {'is a tuning seed' if len(shared) == 1 else 'are tuning seeds'})"
        )
    return seeds


def tuning_evaluation(spec: StudySpec) -> EvaluationConfig:
    """The evaluation the study's trials were scored with (``budget.eval_seeds`` from ``seed``)."""
    from autorl.study._objective import Objective

    return Objective(spec).evaluation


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


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class TestResult:
    """One trial re-evaluated on the held-out seeds."""

    __test__ = False  # not a pytest test class

    trial: int
    tuning_value: float
    """The score the study reported (mean reward on the tuning seeds)."""
    result: EvaluationResult
    """Every test episode."""

    @property
    def reward_mean(self) -> float:
        return self.result.reward_mean

    @property
    def gap(self) -> float:
        """Test score − tuning score (negative: the tuning score was optimistic)."""
        return self.result.reward_mean - self.tuning_value

    def to_dict(self) -> dict[str, Any]:
        r = self.result
        return {
            "trial": self.trial,
            "tuning_value": self.tuning_value,
            "test_reward_mean": r.reward_mean,
            "test_reward_std": r.reward_std,
            "test_success_rate": r.success_rate,
            "test_seeds": list(r.seeds),
            "test_episodes": r.n_episodes,
            "gap": self.gap,
        }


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
    top = top_trials(study, top_k)
    if not top:
        raise AutorlError(f"study {study.study_name!r} has no COMPLETE trial to test")
    missing = [i for i, t in enumerate(top) if _kept(t) is None]
    if missing:
        first = top[missing[0]]
        why = first.user_attrs.get(POLICY_REMOVED_ATTR) or "never kept"
        fix = f"test fewer trials (--top-k {missing[0]})" if missing[0] else "rerun the study keeping policies"
        raise AutorlError(
            f"trial {first.number} (rank {missing[0] + 1} of the top {top_k}) has no kept policy ({why}); "
            f"{fix}, or keep more policies (keep_policies)"
        )
    store = _store(artifact_store, spec)
    results: list[TestResult] = []
    bar: Any = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(top), desc="testing", unit="trial")
    try:
        with _evaluators(spec.task, test_seeds, n_episodes, vectorization, n_envs) as evaluate:
            for t in top:
                learner = load_kept_policy(t, artifact_store=store)
                result = evaluate(learner.predict)
                tested = TestResult(trial=t.number, tuning_value=float(t.value), result=result)  # type: ignore[arg-type]
                d = tested.to_dict()
                _write(study, t, {k: d[k] for k in TEST_ATTRS})
                results.append(tested)
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return results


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


# -- rebuilding a trial's run ------------------------------------------------------------------
def _config_of(trial: FrozenTrial) -> PolicyConfig | None:
    data = trial.user_attrs.get(POLICY_CONFIG_ATTR)
    if not isinstance(data, dict):
        return None
    try:
        return PolicyConfig.from_dict(data)
    except (ConfigError, TypeError, ValueError) as exc:
        raise AutorlError(f"trial {trial.number}: unreadable {POLICY_CONFIG_ATTR} user attr ({exc})") from None


def rebuild_run_spec(spec: StudySpec, trial: FrozenTrial) -> RunSpec:
    """The trial's :class:`~autorl.run.RunSpec`, rebuilt as the objective built it.

    :meth:`Objective.suggest` is replayed on the finished trial (a ``FrozenTrial`` answers
    each ``suggest_*`` with its recorded value, and refuses a name or range it does not hold);
    the fixed values come from ``spec``. The policy config is the trial's ``policy_config``
    user attr when it has one (also a Python ``search_space``'s), else the spec's policy space.

    Raises:
        SpecError: the trial's params do not fit the spec (another spec: pass the study's).
    """
    from autorl.study._objective import Objective

    config = _config_of(trial)
    space = None
    if config is not None:
        fixed = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
        space = lambda _t: dict(fixed)  # noqa: E731
    objective = Objective(spec, search_space=space)
    try:
        latent, policy = objective.suggest(cast(optuna.Trial, trial))
        return objective.run_spec(latent, policy)
    except (ValueError, TypeError, ConfigError) as exc:
        raise SpecError(
            f"trial {trial.number}: its params do not fit this spec's search space ({exc}); "
            "use the spec the study was run with (the study's stored spec, or --spec FILE)"
        ) from None


def _registry(spec: StudySpec, store: ArtifactStore | None = None) -> CVAERegistry:
    return CVAERegistry(storage=spec.storage_url, artifacts=store if store is not None else spec.artifacts_dir)


def _cvae_key_of(spec: StudySpec, run_spec: RunSpec, registry: CVAERegistry) -> str:
    """The CVAE key ``run_spec`` gives (distilling through the spec's cache; nothing is trained)."""
    from autorl.distill import distill_dataset
    from autorl.run import DatasetCache

    assert isinstance(run_spec.cvae, CVAEConfig)
    dataset = DatasetCache().get(run_spec.dataset)
    subset = (
        None
        if run_spec.distill is None
        else distill_dataset(dataset, run_spec.distill, cache_dir=spec.cache_dir, progress=False)
    )
    return registry.key_for(
        run_spec.cvae,
        subset.dataset if subset is not None else dataset,
        source_key=subset.cache_key if subset is not None else None,
    )


# -- 3. export ---------------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    import d3rlpy
    import torch

    from autorl import __version__

    return {
        "autorl": __version__,
        "torch": str(torch.__version__),
        "d3rlpy": str(d3rlpy.__version__),
        "optuna": str(optuna.__version__),
    }


def _pick(study: optuna.Study, trial: int | None, best: bool) -> FrozenTrial:
    if (trial is None) == (not best):
        raise SpecError("give exactly one of --trial N or --best")
    if best:
        top = top_trials(study, 1)
        if not top:
            raise AutorlError(f"study {study.study_name!r} has no COMPLETE trial")
        return top[0]
    assert trial is not None
    t = _trial(study, trial)
    if t.state != TrialState.COMPLETE:
        raise AutorlError(f"trial {trial} is {t.state.name}; only COMPLETE trials have a policy to export")
    return t


def _dataset_fingerprint(study: optuna.Study, spec: StudySpec) -> str | None:
    stored = study.user_attrs.get("dataset_fingerprint")
    if isinstance(stored, str):
        return stored
    if spec.dataset_path.is_file():
        from autorl.data import load_dataset

        return load_dataset(spec.dataset_path).fingerprint()
    return None


def _scores(trial: FrozenTrial, spec: StudySpec) -> dict[str, Any]:
    a = trial.user_attrs
    tuning = tuning_evaluation(spec)
    test = None
    if isinstance(a.get("test_reward_mean"), (int, float)):
        test = {k.removeprefix("test_"): a.get(k) for k in TEST_ATTRS}
    retrain = None
    if isinstance(a.get("retrain_reward_mean"), (int, float)):
        retrain = {k.removeprefix("retrain_"): a.get(k) for k in RETRAIN_ATTRS}
    return {
        "tuning": {
            "reward_mean": trial.value,
            "reward_std": a.get("reward_std"),
            "success_rate": a.get("success_rate"),
            "seeds": list(tuning.seeds),
            "episodes": tuning.n_episodes,
        },
        "test": test,
        "retrain": retrain,
    }


def export_trial(
    study: optuna.Study,
    spec: StudySpec,
    *,
    trial: int | None = None,
    best: bool = False,
    out_dir: str | os.PathLike[str],
    force: bool = False,
    artifact_store: ArtifactStore | str | os.PathLike[str] | None = None,
) -> Path:
    """Write a trial's policy, CVAE and model card into ``out_dir``; returns the directory.

    Files (each written atomically):

    * ``policy.d3`` — the kept policy, byte for byte (``d3rlpy.load_learnable`` loads it;
      ``autorl evaluate out_dir/policy.d3`` evaluates it, reading the model card for its task);
    * ``cvae.pt`` — ``torch.save({"encoder": state_dict, "decoder": state_dict})`` of its CVAE
      (tensors only: ``torch.load(..., weights_only=True)`` reads it); ``cvae.json`` — the
      artifact's key, architecture and metadata;
    * ``model_card.json`` — task, dataset fingerprint, CVAE key, the full :class:`PolicyConfig`,
      the trial's run, tuning/test/retraining scores, versions.

    ``best``: the study's best trial by tuning score (Optuna's ``best_trial``).

    Raises:
        SpecError: not exactly one of ``trial``/``best``, or ``out_dir`` is a file or is not
            empty (pass ``force`` to write into it anyway).
        AutorlError: no such COMPLETE trial, no kept policy, or its CVAE is not in the registry.
    """
    import torch

    from autorl.policy._d3rlpy import load_d3
    from autorl.policy._train import D3_NAME, MODEL_CARD_NAME

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SpecError(f"--out {out}: is a file; give a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise SpecError(f"--out {out}: is not empty; choose another directory or pass --force")
    t = _pick(study, trial, best)
    store = _store(artifact_store, spec)
    aid = _kept(t)
    if aid is None:
        load_kept_policy(t, artifact_store=store)  # raises with the reason
    assert aid is not None
    key = t.user_attrs.get("cvae_key")
    if not isinstance(key, str):
        raise AutorlError(f"trial {t.number} records no cvae_key (a coupled run, or not an autorl study)")
    config = _config_of(t)
    run_spec: RunSpec | None = None
    try:
        run_spec = rebuild_run_spec(spec, t)
    except SpecError:
        if config is None:
            raise
    if config is None:
        assert run_spec is not None
        config = run_spec.policy

    from optuna.artifacts import download_artifact

    from autorl.latent._store import validate_artifact_id

    with tempfile.TemporaryDirectory(prefix="autorl-export-") as tmp:
        d3_tmp = Path(tmp) / D3_NAME
        try:
            download_artifact(artifact_store=store, file_path=str(d3_tmp), artifact_id=validate_artifact_id(aid))
        except Exception as exc:
            raise AutorlError(f"trial {t.number}: its policy artifact {aid} cannot be read ({exc})") from None
        learner = load_d3(d3_tmp)  # refuse to export what cannot be loaded
        policy_bytes = d3_tmp.read_bytes()
    with _registry(spec, store) as registry:
        artifact = registry.load(key)
        entry = registry.show(key)
    buf = io.BytesIO()
    torch.save({"encoder": dict(artifact.encoder_state), "decoder": dict(artifact.decoder_state)}, buf)
    card = {
        "format": "autorl-model-card",
        "schema": MODEL_CARD_SCHEMA,
        "study": study.study_name,
        "trial": t.number,
        "task": spec.task,
        "dataset": {"path": str(spec.dataset_path), "fingerprint": _dataset_fingerprint(study, spec)},
        "cvae": {
            "key": key,
            "artifact_id": entry.artifact_id,
            "subset_key": t.user_attrs.get("subset_key"),
            "architecture": artifact.architecture.to_dict(),
            "steps": artifact.steps,
            "stop_reason": artifact.stop_reason,
            "final_recon_loss": artifact.final_recon_loss,
        },
        "policy": {
            "config": config.to_dict(),
            "mode": learner.mode,
            "artifact_id": aid,
            "policy_steps": t.user_attrs.get("policy_steps"),
            "seed": None if run_spec is None else run_spec.seed,
            "params": dict(t.params),
        },
        "run": None if run_spec is None else run_spec.to_dict(),
        "scores": _scores(t, spec),
        "files": {"policy": D3_NAME, "cvae_weights": "cvae.pt", "cvae_metadata": "cvae.json"},
        "versions": _versions(),
        "exported_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    cvae_meta = {"key": key, "architecture": artifact.architecture.to_dict(), "metadata": artifact.metadata}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / D3_NAME, policy_bytes)
    atomic_write_bytes(out / "cvae.pt", buf.getvalue())
    atomic_write_text(out / "cvae.json", json.dumps(cvae_meta, indent=2, default=str) + "\n")
    atomic_write_text(out / MODEL_CARD_NAME, json.dumps(card, indent=2, default=str) + "\n")
    return out


# -- 4. retraining -----------------------------------------------------------------------------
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


def retrain_trial(
    study: optuna.Study,
    spec: StudySpec,
    *,
    trial: int,
    train_seeds: int = 5,
    workers: int = 1,
    seeds: Sequence[int] | None = None,
    n_episodes: int = DEFAULT_TEST_EPISODES,
    vectorization: Vectorization = "auto",
    log: Callable[[str], None] | None = None,
    seeds_field: str = "evaluation.test_seeds",
) -> RetrainResult:
    """Rerun a COMPLETE trial's exact run with ``train_seeds`` fresh training seeds.

    The :class:`~autorl.run.RunSpec` is rebuilt from the trial's params (:func:`rebuild_run_spec`)
    with training seed ``spec.seed + 1000 + i``; its CVAE key must be the trial's ``cvae_key``
    (checked before anything trains), so every run loads that CVAE from the registry. Each run
    is evaluated on the held-out seeds; the trial gets the ``retrain_*`` user attrs.
    ``workers`` > 1 runs the seeds in that many processes (evaluation then in a sync vector env).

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
    say = log or (lambda _m: None)
    tuning = tuning_evaluation(spec)
    test_seeds = spec_test_seeds(spec) if seeds is None else validate_test_seeds(tuning, seeds, field=seeds_field)
    t = _pick(study, trial, False)
    stored_key = t.user_attrs.get("cvae_key")
    if not isinstance(stored_key, str):
        raise AutorlError(f"trial {trial} records no CVAE key; only decoupled autorl trials can be retrained")
    run_spec = rebuild_run_spec(spec, t)
    assert isinstance(run_spec.cvae, CVAEConfig)  # a study's runs are decoupled
    with _registry(spec) as registry:
        key = _cvae_key_of(spec, run_spec, registry)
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
    if workers == 1:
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
    _write(study, t, result.attrs())
    return result


# -- 5. dashboard ------------------------------------------------------------------------------
def _md(value: object) -> str:
    """A value for a Markdown table cell (pipes and newlines would break the row)."""
    return str(value).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ").replace("`", "'")


def _num(value: object, fmt: str = ".3f") -> str:
    return format(value, fmt) if isinstance(value, (int, float)) and not isinstance(value, bool) else "–"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def annotate_study(study: optuna.Study, *, storage_url: str, top_k: int = 5) -> str:
    """Make the study readable in optuna-dashboard; returns the note's Markdown.

    * the objective is named ``eval_reward`` (``study.set_metric_names``);
    * every finished trial with a ``cvae_key`` gets ``cvae_artifact_id`` (the registry row's
      artifact id, which the dashboard shows next to its ``policy_artifact_id``);
    * a study note (``optuna_dashboard.save_note``): trials by state, the compute ledger's
      totals (CVAE trainings vs reuses, seconds saved, cost vs coupled PLAS), and tuning vs
      test score of the top ``top_k`` trials.
    """
    import optuna_dashboard

    from autorl.study._ledger import compute_report

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.set_metric_names([METRIC_NAME])
    trials = fresh_trials(study)
    keys = {str(t.user_attrs["cvae_key"]) for t in trials if isinstance(t.user_attrs.get("cvae_key"), str)}
    ids: dict[str, str | None] = {}
    if keys:
        with CVAERegistry(storage=storage_url, artifacts=None) as registry:
            for key in keys:
                try:
                    ids[key] = registry.show(key).artifact_id
                except AutorlError:
                    ids[key] = None
    for t in trials:
        used = t.user_attrs.get("cvae_key")
        cvae_aid = ids.get(used) if isinstance(used, str) else None
        if t.state.is_finished() and cvae_aid is not None and t.user_attrs.get(CVAE_ARTIFACT_ATTR) != cvae_aid:
            write_finished_trial_attr(study, t, CVAE_ARTIFACT_ATTR, cvae_aid)
    note = _study_note(study, trials, compute_report(storage_url, study.study_name).totals, top_k)
    optuna_dashboard.save_note(study, note)
    return note


def _study_note(study: optuna.Study, trials: list[FrozenTrial], totals: dict[str, Any], top_k: int) -> str:
    by = {s: sum(1 for t in trials if t.state == s) for s in TrialState}
    ratio = totals.get("cost_ratio_vs_coupled")
    parts = [
        f"## autorl study {_md(study.study_name)}",
        "",
        f"Objective **{METRIC_NAME}**: mean evaluation reward on the tuning seeds (per-seed means, Appendix A.3). "
        f"Trials: {by[TrialState.COMPLETE]} complete, {by[TrialState.PRUNED]} pruned, {by[TrialState.FAIL]} failed.",
        "",
        "### Compute",
        "",
        _table(
            ("", ""),
            [
                ("CVAE trainings / reuses", f"{totals.get('cvae_trainings', 0)} / {totals.get('cvae_reuses', 0)}"),
                ("distinct CVAE keys", str(totals.get("distinct_cvae_keys", 0))),
                (
                    "CVAE seconds trained / saved",
                    f"{_num(totals.get('cvae_seconds_trained'), '.1f')} / {_num(totals.get('cvae_seconds_saved'), '.1f')}",
                ),
                (
                    "actual vs coupled-equivalent seconds",
                    f"{_num(totals.get('actual_seconds'), '.1f')} vs {_num(totals.get('coupled_equivalent_seconds'), '.1f')}",
                ),
                ("cost ratio vs coupled PLAS", _num(ratio)),
            ],
        ),
        "",
        f"### Top {top_k} trials: tuning vs held-out test seeds",
        "",
    ]
    rows = []
    for t in top_trials(study, top_k):
        a = t.user_attrs
        test = a.get("test_reward_mean")
        gap = float(test) - float(t.value) if isinstance(test, (int, float)) and t.value is not None else None
        rows.append(
            (
                str(t.number),
                _num(t.value),
                f"{_num(test)} ± {_num(a.get('test_reward_std'))}" if test is not None else "not tested",
                _num(gap, "+.3f"),
                _num(a.get("test_success_rate"), ".2f"),
                _md(str(a.get("cvae_key", "–"))[:12]),
                _md(a.get(POLICY_ARTIFACT_ATTR, "–") if _kept(t) else a.get(POLICY_REMOVED_ATTR, "not kept")),
            )
        )
    header = ("trial", "tuning reward", "test reward", "gap", "test success", "CVAE", "policy artifact")
    parts.append(_table(header, rows) if rows else "No COMPLETE trial yet.")
    summary = summarize_tests(study)
    if summary.best_on_test is not None:
        parts += [
            "",
            f"Best on the test seeds: **trial {summary.best_on_test}** (best tuning score: trial {summary.best_on_tuning}).",
        ]
    return "\n".join(parts) + "\n"


def annotate_registry(storage_url: str, artifacts: ArtifactStore | str | os.PathLike[str] | None = None) -> str | None:
    """A note on the registry study (``autorl-cvae-registry``) saying what it holds, with a
    table of its CVAEs (key, task, data key, status, steps, stop reason, final loss, users).

    Returns the note's Markdown, or None when the storage has no registry study yet.
    """
    import optuna_dashboard

    from autorl._db import open_optuna_storage
    from autorl.latent import REGISTRY_STUDY

    storage = open_optuna_storage(storage_url)
    try:
        registry_study = optuna.load_study(study_name=REGISTRY_STUDY, storage=storage)
    except KeyError:
        return None
    with CVAERegistry(storage=storage_url, artifacts=artifacts) as registry:
        entries = registry.list()
    rows = []
    for e in entries:
        users = sorted({u.consumer for u in e.uses})
        shown = ", ".join(_md(u) for u in users[:5]) + (f" (+{len(users) - 5})" if len(users) > 5 else "")
        rows.append(
            (
                f"`{e.key[:12]}`",
                _md(e.task or "–"),
                _md((e.source_key or "–")[:12]),
                _md(e.status),
                _num(e.steps, "d"),
                _md(e.stop_reason or "–"),
                _num(e.final_recon_loss, ".4g"),
                f"{len(e.uses)} ({e.reuses} reuses)",
                shown or "–",
            )
        )
    note = (
        "\n".join(
            [
                "## autorl CVAE registry",
                "",
                "This study holds no trials. Each of its artifacts is one trained CVAE (d3rlpy's VAE encoder and "
                "decoder weights plus its training record), stored once under its content-addressed key (the sha256 "
                "of its data, architecture and training settings) and reused frozen by every trial and run that "
                "asks for the same key. The rows live in the `autorl_cvae_artifacts` table; "
                "`autorl registry list|show|gc` manages them.",
                "",
                _table(
                    (
                        "key",
                        "task",
                        "data (source key)",
                        "status",
                        "steps",
                        "stop reason",
                        "final recon loss",
                        "uses",
                        "users",
                    ),
                    rows,
                )
                if rows
                else "No CVAE yet.",
            ]
        )
        + "\n"
    )
    optuna_dashboard.save_note(registry_study, note)
    return note
