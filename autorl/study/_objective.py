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

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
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
from autorl.study._trials import SearchSpace, aggregate, build_run_spec, member_seeds, suggest_trial, tuning_evaluation
from autorl.study.outputs import FAIL_REASON_ATTR, SEEDS_ATTR, keep_policy, keep_seed_policies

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
            how=self.spec.budget.seed_aggregate,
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

    def member_specs(self, trial: optuna.Trial, run_spec: RunSpec) -> tuple[RunSpec, ...]:
        """The runs of a trial's ``budget.seeds_per_trial`` members: ``run_spec`` with each member's
        training seed (:func:`~autorl.study.member_seeds`; member 0's is ``run_spec.seed``)."""
        seeds = member_seeds(self.spec, trial.number)
        if len(seeds) > 1:
            trial.set_user_attr(SEEDS_ATTR, list(seeds))
        return tuple(dataclasses.replace(run_spec, seed=seed) for seed in seeds)

    def account_members(self, trial: optuna.Trial, records: list[RunRecord], *, pruned_at: int | None) -> float:
        """:meth:`account` of a trial of several training seeds (one record per member, in member order).

        A member whose loss went non-finite fails its seed, not the trial: its value is ``None`` in
        ``seed_values``, its reason in ``seed_failures``, and the trial's value aggregates the seeds
        that finished (every report the pruner saw did so too). Only when every seed failed is the
        trial pruned, as a one-seed trial is on a non-finite loss. User attrs besides the one-seed
        ones: ``seeds``, ``seed_values``, ``seed_aggregate``, ``seed_value_std``, ``seed_value_ci95``
        (Student-t 95% interval of the mean), ``seed_failures``, ``policy_artifact_ids`` (one per
        seed; ``policy_artifact_id`` is the seed with the best tuning value, ``policy_seed`` its seed).
        """
        if len(records) == 1:
            return self.account(trial, records[0], pruned_at=pruned_at)
        first = next((r for r in records if r.non_finite is None), records[0])
        self.record_cvae(trial, first.cvae)
        failures = [r.non_finite for r in records]
        trial.set_user_attr("seed_failures", failures if any(failures) else None)  # seeds: set by member_specs
        finished = [r for r in records if r.non_finite is None]
        if not finished:
            why = f"non-finite loss in every seed: {failures[0]}"
            trial.set_user_attr("pruned_reason", why)
            self._record_members(trial, records, "pruned")
            raise optuna.TrialPruned(why)
        trial.set_user_attr("policy_steps", max(r.policy_steps for r in finished))
        trial.set_user_attr("policy_seconds", sum(r.policy_seconds for r in records))
        trial.set_user_attr("eval_seconds", sum(r.eval_seconds for r in records))
        compute = self._record_members(trial, records, "pruned" if pruned_at is not None else "complete")
        trial.set_user_attr("cvae_seconds_saved", compute.cvae_seconds_saved)
        trial.set_user_attr("coupled_equivalent_seconds", compute.coupled_equivalent_seconds)
        kind, how = self.spec.objective.kind, self.spec.budget.seed_aggregate
        finals = [r.final_eval for r in records]
        values = [
            None if f is None or r.non_finite is not None else objective_value(f, kind)
            for r, f in zip(records, finals, strict=True)
        ]
        scored = [v for v in values if v is not None]
        trial.set_user_attr("seed_values", values)
        trial.set_user_attr("seed_aggregate", how)
        if scored:
            trial.set_user_attr("seed_value_std", float(np.std(scored, ddof=1)) if len(scored) > 1 else None)
            trial.set_user_attr("seed_value_ci95", seed_interval(scored))
        episodes = [f for r, f in zip(records, finals, strict=True) if f is not None and r.non_finite is None]
        if episodes and all(f.has_episodes for f in episodes):
            if self.has_success:
                trial.set_user_attr("success_rate", float(np.mean([f.success_rate for f in episodes])))
            trial.set_user_attr("reward_std", float(np.mean([f.reward_std for f in episodes])))
            trial.set_user_attr("env_reward", aggregate([f.reward_mean for f in episodes], how))
        if episodes and all(f.ope is not None for f in episodes):
            opes = [f.ope for f in episodes if f.ope is not None]
            soft = [o.soft_opc for o in opes if o.soft_opc is not None]
            trial.set_user_attr("fqe_value", aggregate([o.value for o in opes], how))
            trial.set_user_attr("soft_opc", float(np.mean(soft)) if len(soft) == len(opes) else None)
            trial.set_user_attr("ope_seconds", sum(r.ope_seconds for r in finished))
        trial.set_user_attr("policy_config", first.spec.policy.to_dict())
        if pruned_at is not None:
            raise optuna.TrialPruned(f"pruned at step {pruned_at}")
        if not scored:
            raise RuntimeError("the run returned no final evaluation")
        keep = self.spec.storage.keep
        if keep.keeps_any:  # COMPLETE trials only (DESIGN.md §8): every seed's policy, the best one first
            keep_seed_policies(
                trial,
                [None if v is None else r.policy for r, v in zip(records, values, strict=True)],
                values,
                artifact_store=self.registry.store,
                config=first.spec.policy,
            )
        return float(aggregate(scored, how))

    def _record_members(self, trial: optuna.Trial, records: list[RunRecord], state: str) -> TrialCompute:
        row = TrialCompute.from_records(
            records, study_name=trial.study.study_name, trial_number=trial.number, state=state
        )
        self.ledger.record(row)
        return row

    def _record(self, trial: optuna.Trial, record: RunRecord, state: str) -> TrialCompute:
        return self._record_members(trial, [record], state)


def seed_interval(values: list[float]) -> list[float] | None:
    """The Student-t 95% confidence interval of the mean of per-seed values (``None`` for one value)."""
    if len(values) < 2:
        return None
    from scipy import stats

    a = np.asarray(values, dtype=np.float64)
    half = float(stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / np.sqrt(len(a)))
    return [float(a.mean()) - half, float(a.mean()) + half]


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
        how: Literal["mean", "median", "iqm"] = "mean",
    ) -> None:
        self.trial = trial
        self.how = how
        self.objective = objective
        self.success = success
        self.steps = steps
        self.wilcoxon = wilcoxon
        self.log = log
        self.n_evals = 0
        self.pruned_at: int | None = None

    def __call__(self, step: int, result: EvaluationResult) -> bool:
        return self.report_members(step, [result])

    def report_members(self, step: int, results: list[EvaluationResult]) -> bool:
        """Report the evaluation at ``step`` of a trial's live seeds (one result per seed), their values
        aggregated (``budget.seed_aggregate``; one seed: its value), and ask whether to prune.

        With WilcoxonPruner the per-episode rewards are aggregated episode by episode (the seeds
        were evaluated on the same env seeds, so the pairing across trials holds)."""
        trial = self.trial
        if self.wilcoxon:
            flat = aggregate([r.episode_rewards.reshape(-1) for r in results], self.how)
            flat = np.atleast_1d(np.asarray(flat, dtype=np.float64))
            for i, value in enumerate(flat):
                trial.report(float(value), self.n_evals * flat.size + i)
        else:
            trial.report(aggregate([objective_value(r, self.objective) for r in results], self.how), step)
        self.n_evals += 1
        parts = []
        if len(results) == 1:
            result = results[0]
            if result.ope is not None:
                parts.append(f"fqe {result.ope.value:.3f}")
            if result.has_episodes:
                parts.append(f"reward {result.reward_mean:.3f} ± {result.reward_std:.3f}")
                if self.success:
                    parts.append(f"success {result.success_rate:.2f}")
        else:
            values = [objective_value(r, self.objective) for r in results]
            shown = ", ".join(f"{v:.3f}" for v in values)
            name = "fqe" if self.objective == "fqe" else "reward"
            parts.append(f"{name} {aggregate(values, self.how):.3f} ({self.how} of {len(values)} seeds: {shown})")
            if self.success and all(r.has_episodes for r in results):
                parts.append(f"success {float(np.mean([r.success_rate for r in results])):.2f}")
        self.log(f"trial {trial.number}: step {step}/{self.steps} {' '.join(parts)}")
        if trial.should_prune():
            self.pruned_at = step
            return True
        return False
