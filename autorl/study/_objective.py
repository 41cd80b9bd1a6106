"""The study objective: one trial = suggest → :class:`~autorl.run.RunSpec` → :func:`~autorl.run.run`.

CONVENTIONS.md habit 6: the objective only orchestrates. Each trial

1. suggests the latent settings (δ, W, P, α and any other ``latent`` key; fixed ones pass
   through) and the policy/critic parameters (the spec's space, or a user
   ``search_space(trial) -> dict``);
2. builds the trial's :class:`~autorl.run.RunSpec` from them (:func:`~autorl.study._trials.build_run_spec`,
   which export, retraining and held-out tests share);
3. runs it with the worker's registry and evaluator (:func:`autorl.run.run`: D′ cached by key,
   the CVAE trained once per key and reused frozen, decoupled PLAS on D_full), reporting every
   evaluation to Optuna (``trial.report`` + ``trial.should_prune``) from ``on_eval``;
4. records the CVAE key, subset key, reuse flag and compute figures as user attrs and in the
   ledger. A NaN/inf loss prunes the trial (RL Zoo's habit) instead of failing it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import optuna
from optuna.trial import TrialState

from autorl._redact import redact_text
from autorl.latent import CVAERegistry
from autorl.policy import (
    EvaluationConfig,
    EvaluationResult,
    OfflineEvaluator,
    PolicyConfig,
    PolicyEvaluator,
)
from autorl.run import CVAEUse, DatasetCache, RunRecord, RunSpec, run
from autorl.study._ledger import Ledger, TrialCompute
from autorl.study._optuna import uses_wilcoxon
from autorl.study._spec import StudySpec
from autorl.study._trials import SearchSpace, build_run_spec, suggest_trial, tuning_evaluation
from autorl.study.outputs import FAIL_REASON_ATTR, keep_policy

__all__ = ["Objective", "SearchSpace", "TrialReporter", "fail_reason", "spent_trials"]


def fail_reason(exc: BaseException, *, storage_url: str | None = None) -> str:
    """The one line a trial that failed with ``exc`` records as its ``fail_reason`` (passwords masked)."""
    from autorl._db import describe_error

    return redact_text(describe_error(exc), [storage_url or ""])


def spent_trials(study: optuna.Study) -> int:
    """Trials that spent the study's budget: COMPLETE, PRUNED, and FAIL by an error of their own
    (``fail_reason``), so a study whose every trial fails ends instead of asking for more. A killed
    worker's trial (FAIL without a reason) is retried as a new trial, and does not count."""
    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL))
    return sum(1 for t in trials if t.state != TrialState.FAIL or FAIL_REASON_ATTR in t.user_attrs)


class Objective:
    """Callable objective for ``study.optimize`` (maximises the final mean evaluation reward).

    ``vectorization`` is the evaluation's: ``auto`` spreads episodes over every core, which is
    right for one worker; the runner passes ``sync`` to each of several local workers so that
    they do not oversubscribe the cores. ``threads``: torch threads of training (default
    ``budget.threads`` resolved for one worker: every core this process may use).

    Example:
        >>> import optuna, autorl
        >>> spec = autorl.load_spec("studies/quickstart.yaml")  # doctest: +SKIP
        >>> study = optuna.create_study(direction="maximize")  # doctest: +SKIP
        >>> study.optimize(autorl.Objective(spec), n_trials=2)  # doctest: +SKIP
    """

    def __init__(
        self,
        spec: StudySpec,
        *,
        search_space: SearchSpace | None = None,
        storage_url: str | None = None,
        log: Callable[[str], None] | None = None,
        vectorization: Literal["auto", "sync", "async"] = "auto",
        threads: int | None = None,
    ) -> None:
        self.spec = spec
        self.threads = spec.budget.torch_threads() if threads is None else threads
        """Torch threads of this worker's training (CVAEs and policy updates; ``budget.threads``)."""
        self.vectorization = vectorization
        self.search_space = search_space
        self.storage_url = storage_url or spec.storage_url
        self._log = log or (lambda _msg: None)
        self._datasets = DatasetCache()
        self._registry: CVAERegistry | None = None
        self._ledger: Ledger | None = None
        self._evaluator: PolicyEvaluator | OfflineEvaluator | None = None

    # -- lazily opened resources (one per worker process) ---------------------------------
    @property
    def log(self) -> Callable[[str], None]:
        """Where per-trial progress lines go."""
        return self._log

    @property
    def datasets(self) -> DatasetCache:
        """D_full, loaded once per process."""
        return self._datasets

    @property
    def registry(self) -> CVAERegistry:
        if self._registry is None:
            self._registry = CVAERegistry(
                storage=self.storage_url, artifacts=self.spec.artifacts_dir, num_threads=self.threads
            )
        return self._registry

    @property
    def ledger(self) -> Ledger:
        if self._ledger is None:
            self._ledger = Ledger(self.storage_url)
        return self._ledger

    @property
    def evaluation(self) -> EvaluationConfig:
        """The tuning evaluation (:func:`~autorl.study._trials.tuning_evaluation`)."""
        return tuning_evaluation(self.spec, vectorization=self.vectorization)

    @property
    def evaluator(self) -> PolicyEvaluator | OfflineEvaluator:
        """One vector env per worker, reused by every trial (building it costs seconds)."""
        if self._evaluator is None:
            self._evaluator = self.make_evaluator()
        return self._evaluator

    def make_evaluator(self, *, members: int = 1) -> PolicyEvaluator | OfflineEvaluator:
        """What scores a trial: the env protocol, or FQE on the held-out split (with the env beside it
        unless ``evaluation: none``)."""
        env = PolicyEvaluator(self.spec.task, self.evaluation, members=members) if self.spec.evaluation.env else None
        if self.spec.objective.kind != "fqe":
            assert env is not None
            return env
        heldout = self._datasets.heldout(self.spec.dataset_ref)
        return OfflineEvaluator(heldout, self.spec.objective.fqe, env=env)

    def close(self) -> None:
        """Release the evaluator's env workers and the database engines."""
        if self._evaluator is not None:
            self._evaluator.close()
            self._evaluator = None
        if self._ledger is not None:
            self._ledger.dispose()
            self._ledger = None
        if self._registry is not None:
            self._registry.close()
            self._registry = None

    # -- the trial -------------------------------------------------------------------------
    def suggest(self, trial: optuna.Trial) -> tuple[dict[str, Any], PolicyConfig]:
        """The trial's latent settings and policy config (:func:`~autorl.study._trials.suggest_trial`)."""
        return suggest_trial(self.spec, trial, search_space=self.search_space)

    def run_spec(self, latent: dict[str, Any], policy: PolicyConfig) -> RunSpec:
        """The run of one trial (:func:`~autorl.study._trials.build_run_spec`)."""
        return build_run_spec(self.spec, latent, policy, vectorization=self.vectorization)

    def __call__(self, trial: optuna.Trial) -> float:
        try:
            return self._trial(trial)
        except optuna.TrialPruned:
            raise
        except Exception as exc:  # FAIL, with the reason the study summary names
            trial.set_user_attr(FAIL_REASON_ATTR, fail_reason(exc, storage_url=self.storage_url))
            raise

    def _trial(self, trial: optuna.Trial) -> float:
        latent, config = self.suggest(trial)
        run_spec = self.run_spec(latent, config)
        reporter = self.reporter(trial, run_spec)
        record = run(
            run_spec,
            registry=self.registry,
            evaluator=self.evaluator,
            on_eval=reporter,
            consumer=self.consumer(trial),
            datasets=self._datasets,
            cache_dir=self.spec.cache_dir,
            log=lambda m: self._log(f"trial {trial.number}: {m}"),
            on_cvae=lambda cvae: self.record_cvae(trial, cvae),
            num_threads=self.threads,
        )
        return self.account(trial, record, pruned_at=reporter.pruned_at)

    def record_cvae(self, trial: optuna.Trial, cvae: CVAEUse) -> None:
        """The trial's CVAE user attrs, set as soon as it has its CVAE (a running trial shows them)."""
        trial.set_user_attr("cvae_key", cvae.key)
        trial.set_user_attr("subset_key", cvae.subset_key)
        trial.set_user_attr("cvae_reused", cvae.reused)
        trial.set_user_attr("cvae_steps", cvae.steps)
        trial.set_user_attr("cvae_stop_reason", cvae.stop_reason)

    def consumer(self, trial: optuna.Trial) -> str:
        """Who uses the trial's CVAE, as the registry records it."""
        return f"{trial.study.study_name}#{trial.number}"

    def reporter(self, trial: optuna.Trial, run_spec: RunSpec) -> TrialReporter:
        """The trial's ``on_eval``: report each evaluation to Optuna and ask whether to prune."""
        return TrialReporter(
            trial,
            steps=run_spec.steps,
            wilcoxon=uses_wilcoxon(self.spec.pruner),
            log=self._log,
            objective=self.spec.objective.kind,
            success=self.has_success,
        )

    @property
    def has_success(self) -> bool:
        """Whether the task has a success signal (Fetch, or goals in the observation); Hopper has none."""
        from autorl.data import resolve_task

        return resolve_task(self.spec.task).goal_layout is not None

    def account(self, trial: optuna.Trial, record: RunRecord, *, pruned_at: int | None) -> float:
        """User attrs and the ledger row of a finished run; its value, or :class:`optuna.TrialPruned`.

        A NaN/inf loss prunes the trial (RL Zoo's habit) instead of failing it.
        """
        self.record_cvae(trial, record.cvae)
        if record.non_finite is not None:
            trial.set_user_attr("pruned_reason", f"non-finite loss: {record.non_finite}")
            self._record(trial, record, "pruned")
            raise optuna.TrialPruned(f"non-finite loss: {record.non_finite}")
        trial.set_user_attr("policy_steps", record.policy_steps)
        trial.set_user_attr("policy_seconds", record.policy_seconds)
        trial.set_user_attr("eval_seconds", record.eval_seconds)
        compute = self._record(trial, record, "pruned" if pruned_at is not None else "complete")
        trial.set_user_attr("cvae_seconds_saved", compute.cvae_seconds_saved)
        trial.set_user_attr("coupled_equivalent_seconds", compute.coupled_equivalent_seconds)
        final = record.final_eval
        if final is not None and final.has_episodes:
            if self.has_success:
                trial.set_user_attr("success_rate", final.success_rate)
            trial.set_user_attr("reward_std", final.reward_std)
            trial.set_user_attr("env_reward", final.reward_mean)
        if final is not None and final.ope is not None:
            trial.set_user_attr("fqe_value", final.ope.value)
            trial.set_user_attr("soft_opc", final.ope.soft_opc)
            trial.set_user_attr("ope_seconds", record.ope_seconds)
        trial.set_user_attr("policy_config", record.spec.policy.to_dict())
        if pruned_at is not None:
            raise optuna.TrialPruned(f"pruned at step {pruned_at}")
        if final is None:
            raise RuntimeError("the run returned no final evaluation")
        keep = self.spec.storage.keep
        if keep.keeps_any and record.policy is not None:  # COMPLETE trials only (DESIGN.md §8)
            keep_policy(trial, record.policy, artifact_store=self.registry.store, config=record.spec.policy)
        return objective_value(final, self.spec.objective.kind)

    def _record(self, trial: optuna.Trial, record: RunRecord, state: str) -> TrialCompute:
        row = TrialCompute.from_record(
            record, study_name=trial.study.study_name, trial_number=trial.number, state=state
        )
        self.ledger.record(row)
        return row


def objective_value(result: EvaluationResult, kind: str) -> float:
    """A trial's value from one evaluation: FQE's estimate (``fqe``) or the mean env reward (``env``)."""
    if kind == "fqe":
        if result.ope is None:
            raise RuntimeError("an fqe objective got an evaluation without an FQE estimate")
        return float(result.ope.value)
    return result.reward_mean


class TrialReporter:
    """``on_eval`` of one trial: ``trial.report`` then ``trial.should_prune`` at every evaluation.

    WilcoxonPruner compares per-episode rewards, paired across trials by identical env seeds,
    so with it every episode's reward is reported (step = evaluation index × episodes + episode).
    """

    def __init__(
        self,
        trial: optuna.Trial,
        *,
        steps: int,
        wilcoxon: bool,
        log: Callable[[str], None],
        objective: str = "env",
        success: bool = True,
    ) -> None:
        self.trial = trial
        self.objective = objective
        self.success = success
        self.steps = steps
        self.wilcoxon = wilcoxon
        self.log = log
        self.n_evals = 0
        self.pruned_at: int | None = None

    def __call__(self, step: int, result: EvaluationResult) -> bool:
        trial = self.trial
        if self.wilcoxon:
            flat = result.episode_rewards.reshape(-1)
            for i, value in enumerate(flat):
                trial.report(float(value), self.n_evals * flat.size + i)
        else:
            trial.report(objective_value(result, self.objective), step)
        self.n_evals += 1
        parts = []
        if result.ope is not None:
            parts.append(f"fqe {result.ope.value:.3f}")
        if result.has_episodes:
            parts.append(f"reward {result.reward_mean:.3f} ± {result.reward_std:.3f}")
            if self.success:
                parts.append(f"success {result.success_rate:.2f}")
        self.log(f"trial {trial.number}: step {step}/{self.steps} {' '.join(parts)}")
        if trial.should_prune():
            self.pruned_at = step
            return True
        return False
