"""The study objective: one trial = suggest → subset → registry → decoupled PLAS → evaluations.

CONVENTIONS.md habit 6: the objective only orchestrates. Each trial

1. suggests the latent settings (δ, W, P, α; fixed ones pass through) and the policy/critic
   parameters (the spec's space, or a user ``search_space(trial) -> dict``);
2. distils D_full to the top-α subset D′ (cached by key, Algorithm 1);
3. asks the registry for the CVAE of (D′, δ, W, P, CVAE settings): trained once, reused frozen;
4. trains decoupled PLAS on D_full (Section 4.3's hybrid scheme), evaluating every
   ``eval_every`` steps: each evaluation is ``trial.report`` + ``trial.should_prune``;
5. records the CVAE key, subset key, reuse flag and compute figures as user attrs and in the
   ledger. A NaN/inf loss prunes the trial (RL Zoo's habit) instead of failing it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import optuna

from autorl.data import OfflineDataset, load_dataset
from autorl.distill import DistillConfig, DistillResult, distill_dataset
from autorl.errors import NonFiniteLossError, SpecError
from autorl.latent import CVAEConfig, CVAERegistry
from autorl.policy import EvaluationConfig, EvaluationResult, PolicyConfig, PolicyEvaluator, train_policy
from autorl.study._ledger import Ledger, TrialCompute
from autorl.study._optuna import uses_wilcoxon
from autorl.study._space import suggest
from autorl.study._spec import StudySpec

__all__ = ["LATENT_PARAMS", "Objective", "SearchSpace", "cvae_config_for"]

SearchSpace = Callable[[optuna.Trial], dict[str, Any]]
"""A user's policy/critic space: returns ``PolicyConfig`` keyword arguments for a trial."""

LATENT_PARAMS = ("delta", "window", "patience", "alpha")


def cvae_config_for(spec: StudySpec, latent: dict[str, Any]) -> CVAEConfig:
    """The registry's CVAE config for one trial's latent settings."""
    ls = spec.latent
    return CVAEConfig(
        learning_rate=ls.learning_rate,
        beta=ls.beta,
        batch_size=ls.batch_size,
        hidden_units=tuple(ls.hidden_units),
        activation=ls.activation,
        delta=float(latent["delta"]),
        window=int(latent["window"]),
        patience=int(latent["patience"]),
        max_steps=ls.max_steps,
        fixed_steps=ls.fixed_steps,
        seed=ls.seed,
    )


class Objective:
    """Callable objective for ``study.optimize`` (maximises the final mean evaluation reward).

    ``vectorization`` is the evaluation's: ``auto`` spreads episodes over every core, which is
    right for one worker; the runner passes ``sync`` to each of several local workers so that
    they do not oversubscribe the cores.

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
    ) -> None:
        self.spec = spec
        self.vectorization = vectorization
        self.search_space = search_space
        self.storage_url = storage_url or spec.storage_url
        self._log = log or (lambda _msg: None)
        self._dataset: OfflineDataset | None = None
        self._registry: CVAERegistry | None = None
        self._ledger: Ledger | None = None
        self._evaluator: PolicyEvaluator | None = None

    # -- lazily opened resources (one per worker process) ---------------------------------
    @property
    def dataset(self) -> OfflineDataset:
        if self._dataset is None:
            path = self.spec.dataset_path
            if not Path(path).exists():
                raise SpecError(f"dataset.path: {path} does not exist; run `autorl optimize` once to collect it")
            self._dataset = load_dataset(path)
        return self._dataset

    @property
    def registry(self) -> CVAERegistry:
        if self._registry is None:
            self._registry = CVAERegistry(storage=self.storage_url, artifacts=self.spec.artifacts_dir)
        return self._registry

    @property
    def ledger(self) -> Ledger:
        if self._ledger is None:
            self._ledger = Ledger(self.storage_url)
        return self._ledger

    @property
    def evaluation(self) -> EvaluationConfig:
        b = self.spec.budget
        return EvaluationConfig(
            n_seeds=int(b.resolved("eval_seeds")),
            n_episodes=int(b.resolved("eval_episodes")),
            seed=self.spec.seed,
            vectorization=self.vectorization,
        )

    @property
    def evaluator(self) -> PolicyEvaluator:
        """One vector env per worker, reused by every trial (building it costs seconds)."""
        if self._evaluator is None:
            self._evaluator = PolicyEvaluator(self.spec.task, self.evaluation)
        return self._evaluator

    def close(self) -> None:
        """Release the evaluator's env workers and the database engines."""
        if self._evaluator is not None:
            self._evaluator.close()
            self._evaluator = None
        if self._ledger is not None:
            self._ledger.dispose()
            self._ledger = None

    # -- the trial -------------------------------------------------------------------------
    def suggest(self, trial: optuna.Trial) -> tuple[dict[str, Any], PolicyConfig]:
        """The trial's latent settings and policy config."""
        latent = {n: suggest(trial, n, getattr(self.spec.latent, n)) for n in LATENT_PARAMS}
        if self.search_space is not None:
            params = dict(self.search_space(trial))
        else:
            params = {n: suggest(trial, n, v) for n, v in self.spec.policy.items()}
        return latent, PolicyConfig(**params)

    def distill(self, alpha: float) -> DistillResult | None:
        d = self.spec.distill
        if not d.enabled:
            return None
        config = DistillConfig(
            alpha=float(alpha), k=d.k, w_tq=d.w_tq, w_saco=d.w_saco, tau=d.tau, min_length=d.min_length, seed=d.seed
        )
        return distill_dataset(self.dataset, config, cache_dir=self.spec.cache_dir, progress=False)

    def __call__(self, trial: optuna.Trial) -> float:
        spec, budget = self.spec, self.spec.budget
        latent, config = self.suggest(trial)
        study_name = trial.study.study_name

        t0 = time.perf_counter()
        subset = self.distill(latent["alpha"])
        distill_seconds = time.perf_counter() - t0
        cvae_data = subset.dataset if subset is not None else self.dataset
        built = self.registry.get_or_train(
            cvae_config_for(spec, latent),
            cvae_data,
            consumer=f"{study_name}#{trial.number}",
            source_key=subset.cache_key if subset is not None else None,
            progress=False,
        )
        artifact = built.artifact
        art_steps = int(artifact.metadata.get("steps", built.steps))
        art_seconds = float(artifact.metadata.get("seconds", built.seconds))
        trial.set_user_attr("cvae_key", built.key)
        trial.set_user_attr("subset_key", subset.cache_key if subset is not None else None)
        trial.set_user_attr("cvae_reused", bool(built.reused))
        trial.set_user_attr("cvae_steps", art_steps)
        trial.set_user_attr("cvae_stop_reason", str(artifact.metadata.get("stop_reason", built.stop_reason)))
        self._log(
            f"trial {trial.number}: cvae {built.key[:10]} {'reused' if built.reused else 'trained'} "
            f"({art_steps} steps, {art_seconds:.1f}s)"
        )

        wilcoxon = uses_wilcoxon(spec.pruner)
        n_evals = 0
        pruned_at: int | None = None
        policy_steps = int(budget.resolved("policy_steps"))

        def on_eval(step: int, result: EvaluationResult) -> bool:
            nonlocal n_evals, pruned_at
            if wilcoxon:
                flat = result.episode_rewards.reshape(-1)
                for i, value in enumerate(flat):
                    trial.report(float(value), n_evals * flat.size + i)
            else:
                trial.report(result.reward_mean, step)
            n_evals += 1
            self._log(
                f"trial {trial.number}: step {step}/{policy_steps} reward {result.reward_mean:.3f} "
                f"± {result.reward_std:.3f} success {result.success_rate:.2f}"
            )
            if trial.should_prune():
                pruned_at = step
                return True
            return False

        state = "complete"
        try:
            result = train_policy(
                self.dataset,
                latent=artifact,
                steps=policy_steps,
                config=config,
                eval_every=int(budget.resolved("eval_every")),
                evaluation=self.evaluation,
                evaluator=self.evaluator,
                callback=on_eval,
                seed=spec.seed,
            )
        except NonFiniteLossError as exc:
            trial.set_user_attr("pruned_reason", f"non-finite loss: {exc}")
            self._record(trial, built, subset, art_steps, art_seconds, distill_seconds, 0, 0.0, 0.0, "pruned")
            raise optuna.TrialPruned(f"non-finite loss: {exc}") from None
        if pruned_at is not None:
            state = "pruned"
        trial.set_user_attr("policy_steps", result.policy_steps)
        trial.set_user_attr("policy_seconds", result.policy_seconds)
        trial.set_user_attr("eval_seconds", result.eval_seconds)
        compute = self._record(
            trial,
            built,
            subset,
            art_steps,
            art_seconds,
            distill_seconds,
            result.policy_steps,
            result.policy_seconds,
            result.eval_seconds,
            state,
        )
        trial.set_user_attr("cvae_seconds_saved", compute.cvae_seconds_saved)
        trial.set_user_attr("coupled_equivalent_seconds", compute.coupled_equivalent_seconds)
        final = result.final_eval
        if final is not None:
            trial.set_user_attr("success_rate", final.success_rate)
            trial.set_user_attr("reward_std", final.reward_std)
        if pruned_at is not None:
            raise optuna.TrialPruned(f"pruned at step {pruned_at}")
        if final is None:
            raise RuntimeError("train_policy returned no final evaluation")
        return final.reward_mean

    def _record(
        self,
        trial: optuna.Trial,
        built: Any,
        subset: DistillResult | None,
        art_steps: int,
        art_seconds: float,
        distill_seconds: float,
        policy_steps: int,
        policy_seconds: float,
        eval_seconds: float,
        state: str,
    ) -> TrialCompute:
        row = TrialCompute(
            study_name=trial.study.study_name,
            trial_number=trial.number,
            state=state,
            cvae_key=built.key,
            subset_key=subset.cache_key if subset is not None else None,
            cvae_reused=bool(built.reused),
            cvae_steps=0 if built.reused else art_steps,
            cvae_seconds=0.0 if built.reused else float(built.seconds),
            cvae_seconds_saved=art_seconds if built.reused else 0.0,
            artifact_steps=art_steps,
            artifact_seconds=art_seconds,
            distill_seconds=distill_seconds,
            policy_steps=policy_steps,
            policy_seconds=policy_seconds,
            eval_seconds=eval_seconds,
        )
        self.ledger.record(row)
        return row
