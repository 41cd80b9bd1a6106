"""Stage 2 training loop (Algorithm 2, lines 15–23) with periodic evaluation.

:func:`train_policy` trains either

* the **decoupled** PLAS — ``latent=`` a :class:`~autorl.latent.CVAEArtifact`: the frozen ψ*
  is loaded (line 15), then every step samples a batch from D_full (line 17), decodes
  ``a = D_ψ*(π_φ(s), s)`` (lines 18–19) and updates critic then actor (lines 20–21); or
* the **coupled baseline** — ``latent=`` a :class:`~autorl.policy.CoupledCVAEConfig`: stock
  PLAS whose first ``warmup_fraction × steps`` steps train only its CVAE on D_full.

Every ``eval_every`` *policy* steps (gradient steps of actor/critic, i.e. after any warm-up)
the policy is evaluated and ``callback(policy_step, result)`` is called; a truthy return stops
training (Optuna pruning: ``trial.report`` then ``trial.should_prune``). A NaN/inf loss raises
:class:`~autorl.errors.NonFiniteLossError`. With ``out_dir`` a checkpoint is written atomically
at every evaluation and at the end, and :func:`load_policy` / :func:`evaluate_checkpoint`
read it back; they also read d3rlpy's ``.d3`` file of an exported policy (``autorl export``:
``policy.d3`` next to its ``model_card.json``).

The checkpoint format and its readers are :mod:`autorl.policy._checkpoint`'s.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from autorl._fs import atomic_write_text
from autorl.errors import TrainingError
from autorl.latent._artifact import CVAEArchitecture, CVAEArtifact
from autorl.policy._checkpoint import CHECKPOINT_NAME, Mode, write_checkpoint
from autorl.policy._config import CoupledCVAEConfig, EvaluationConfig, PolicyConfig
from autorl.policy._d3rlpy import PLASLearner, TransitionSampler, build_coupled, build_decoupled
from autorl.policy._evaluate import EvaluationResult, Evaluator, PolicyEvaluator

if TYPE_CHECKING:
    from autorl.data import OfflineDataset

__all__ = ["EvalCallback", "EvaluationRecord", "TrainResult", "train_policy"]


EvalCallback = Callable[[int, EvaluationResult], "bool | None"]
"""``(policy_step, result) -> stop?``; return ``True`` to stop training (e.g. pruned)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class EvaluationRecord:
    """One periodic evaluation of a training run."""

    policy_step: int
    """Actor/critic gradient steps done when evaluated (the step reported to Optuna)."""
    step: int
    """All gradient steps done, warm-up included."""
    result: EvaluationResult
    losses: dict[str, float]
    """Mean losses (``loss/critic``, ``loss/actor``) since the previous evaluation."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "policy_step": self.policy_step,
            "step": self.step,
            "losses": dict(self.losses),
            **self.result.to_dict(),
        }


@dataclass(frozen=True, kw_only=True, eq=False)
class TrainResult:
    """What a training run did and cost (the study ledger's policy/eval columns)."""

    mode: Mode
    task: str
    steps: int
    """Gradient steps done, warm-up included."""
    policy_steps: int
    """Actor/critic gradient steps done."""
    warmup_steps: int
    """CVAE warm-up steps done (coupled baseline; 0 for the decoupled PLAS)."""
    seconds: float
    """Wall-clock seconds of the whole call (setup, training, evaluation, checkpoints)."""
    policy_seconds: float
    """Seconds spent in actor/critic gradient steps (batch sampling included)."""
    warmup_seconds: float
    """Seconds spent in CVAE warm-up steps (coupled baseline)."""
    eval_seconds: float
    """Seconds spent evaluating."""
    checkpoint: str | None
    """Path of the last checkpoint (``None`` without ``out_dir``)."""
    final_eval: EvaluationResult | None
    """The last evaluation (``None`` when no evaluation ran)."""
    evaluations: tuple[EvaluationRecord, ...]
    """Every evaluation in order (the last one is ``final_eval``)."""
    stop_reason: Literal["steps", "callback"]
    """``steps``: all steps done; ``callback``: the callback asked to stop."""
    config: PolicyConfig
    cvae_key: str | None = None
    """Key of the frozen CVAE artifact (decoupled)."""
    final_losses: dict[str, float] = field(default_factory=dict)
    """Mean losses over the last window of steps."""
    learner: PLASLearner | None = field(default=None, repr=False)
    """The trained PLAS (not serialised): :meth:`PLASLearner.save_d3` writes it in d3rlpy's format."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "task": self.task,
            "steps": self.steps,
            "policy_steps": self.policy_steps,
            "warmup_steps": self.warmup_steps,
            "seconds": self.seconds,
            "policy_seconds": self.policy_seconds,
            "warmup_seconds": self.warmup_seconds,
            "eval_seconds": self.eval_seconds,
            "checkpoint": self.checkpoint,
            "final_eval": None if self.final_eval is None else self.final_eval.to_dict(),
            "evaluations": [e.to_dict() for e in self.evaluations],
            "stop_reason": self.stop_reason,
            "config": self.config.to_dict(),
            "cvae_key": self.cvae_key,
            "final_losses": dict(self.final_losses),
        }


class _LossWindow:
    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, losses: dict[str, float]) -> None:
        for k, v in losses.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
            self.counts[k] = self.counts.get(k, 0) + 1

    def pop(self) -> dict[str, float]:
        out = {k: self.sums[k] / self.counts[k] for k in self.sums}
        self.sums, self.counts = {}, {}
        return out


def train_policy(
    dataset: OfflineDataset,
    *,
    latent: CVAEArtifact | CoupledCVAEConfig,
    steps: int,
    config: PolicyConfig | None = None,
    eval_every: int = 0,
    evaluation: EvaluationConfig | None = None,
    callback: EvalCallback | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    seed: int = 0,
    expected_architecture: CVAEArchitecture | None = None,
    final_eval: bool = True,
    evaluator: Evaluator | None = None,
    num_threads: int | None = 1,
    device: str = "cpu:0",
) -> TrainResult:
    """Train PLAS on ``dataset`` (D_full) with periodic evaluation (Algorithm 2, lines 15–23).

    Args:
        dataset: the full dataset D_full (Section 4.3, Stage 2: the policy always trains on it).
        latent: a CVAE artifact (decoupled PLAS, frozen decoder) or a
            :class:`CoupledCVAEConfig` (the stock coupled baseline).
        steps: gradient steps in total (coupled: warm-up included).
        config: actor/critic hyperparameters (default: d3rlpy's).
        eval_every: evaluate every this many policy steps (0: only the final evaluation).
        evaluation: the evaluation protocol (default 10 seeds × 10 episodes).
        callback: called after each evaluation with ``(policy_step, result)``; return ``True``
            to stop training.
        out_dir: where ``checkpoint.zip`` and ``train.json`` go (``None``: no files).
        seed: seed of network initialisation, batch sampling and (coupled) the CVAE's noise.
        expected_architecture: decoupled only: the CVAE architecture the caller expects; by
            default the one PLAS builds for the dataset's sizes with the artifact's layers.
        final_eval: evaluate after the last step (if that step was not just evaluated).
        evaluator: reuse an open :class:`PolicyEvaluator` (its task must be the dataset's; its
            config replaces ``evaluation``), e.g. one per study worker across trials, which
            saves creating the envs each time; else one is created and closed here.
        num_threads: ``torch.set_num_threads`` for this process (``None``: leave as is).
        device: torch device.

    Returns:
        A :class:`TrainResult`.

    Raises:
        TrainingError: bad arguments, or an artifact that does not fit the dataset.
        NonFiniteLossError: a loss became NaN or infinite.

    Example:
        >>> from autorl.data import make_synthetic_dataset
        >>> from autorl.policy import CoupledCVAEConfig, train_policy
        >>> ds = make_synthetic_dataset(n_episodes=4)
        >>> r = train_policy(ds, latent=CoupledCVAEConfig(), steps=4, final_eval=False)
        >>> (r.warmup_steps, r.policy_steps)
        (2, 2)
    """
    import torch

    t_start = time.perf_counter()
    config = config or PolicyConfig()
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise TrainingError(f"steps must be a positive integer, got {steps!r}")
    if not isinstance(eval_every, int) or eval_every < 0:
        raise TrainingError(f"eval_every must be ≥ 0 (0: final evaluation only), got {eval_every!r}")
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    torch.manual_seed(seed)
    task = dataset.task
    obs_size, act_size = int(dataset.observations.shape[1]), int(dataset.actions.shape[1])

    cvae_key: str | None
    coupled: CoupledCVAEConfig | None
    if isinstance(latent, CVAEArtifact):
        mode: Mode = "decoupled"
        learner = build_decoupled(
            config,
            latent,
            observation_size=obs_size,
            action_size=act_size,
            expected=expected_architecture,
            seed=seed,
            device=device,
        )
        cvae_key, coupled = latent.key, None
    elif isinstance(latent, CoupledCVAEConfig):
        mode = "coupled"
        learner = build_coupled(
            config, latent, observation_size=obs_size, action_size=act_size, total_steps=steps, seed=seed, device=device
        )
        cvae_key, coupled = None, latent
    else:
        raise TrainingError(f"latent must be a CVAEArtifact or a CoupledCVAEConfig, got {type(latent).__name__}")

    warmup = learner.warmup_steps
    policy_total = steps - warmup
    sampler = TransitionSampler(dataset, batch_size=config.batch_size, rng=np.random.default_rng(seed))
    ckpt_path = Path(out_dir) / CHECKPOINT_NAME if out_dir is not None else None
    meta_base = {
        "mode": mode,
        "task": task.name,
        "config": config.to_dict(),
        "architecture": learner.architecture.to_dict(),
        "warmup_steps": warmup,
        "coupled": None if coupled is None else coupled.to_dict(),
        "cvae_key": cvae_key,
        "dataset_fingerprint": dataset.fingerprint() if ckpt_path is not None else None,
        "seed": seed,
    }

    own_evaluator = evaluator is None
    needs_eval = final_eval or eval_every > 0
    if evaluator is not None and evaluator.task.name != task.name:
        raise TrainingError(f"evaluator is for {evaluator.task.name} but the dataset is {task.name}")
    warmup_seconds = policy_seconds = eval_seconds = 0.0
    records: list[EvaluationRecord] = []
    window = _LossWindow()
    last_losses: dict[str, float] = {}
    stop_reason: Literal["steps", "callback"] = "steps"
    checkpoint: str | None = None
    done_policy = 0
    try:
        if warmup:  # coupled baseline: PLAS trains only its CVAE in these steps
            t = time.perf_counter()
            for _ in range(warmup):
                window.add(learner.update(sampler.sample()))
            warmup_seconds = time.perf_counter() - t
            last_losses = window.pop()

        if needs_eval and evaluator is None:
            evaluator = PolicyEvaluator(task, evaluation)

        def evaluate_now() -> bool:
            nonlocal eval_seconds, last_losses, checkpoint
            assert evaluator is not None
            t_eval = time.perf_counter()
            result = evaluator.evaluate(learner.predict)
            eval_seconds += time.perf_counter() - t_eval
            last_losses = window.pop() or last_losses
            records.append(
                EvaluationRecord(policy_step=done_policy, step=warmup + done_policy, result=result, losses=last_losses)
            )
            if ckpt_path is not None:
                checkpoint = write_checkpoint(ckpt_path, learner, meta_base, policy_steps=done_policy)
            return bool(callback(done_policy, result)) if callback is not None else False

        t = time.perf_counter()
        while done_policy < policy_total:
            window.add(learner.update(sampler.sample()))
            done_policy += 1
            if eval_every and done_policy % eval_every == 0:
                policy_seconds += time.perf_counter() - t
                if evaluate_now() and done_policy < policy_total:
                    stop_reason = "callback"
                    break
                t = time.perf_counter()
        else:
            policy_seconds += time.perf_counter() - t
            last_eval_step = records[-1].policy_step if records else -1
            if final_eval and last_eval_step != done_policy:
                evaluate_now()  # the run is complete: a stop request changes nothing
        if window.counts:
            last_losses = window.pop()
        if ckpt_path is not None and (not records or records[-1].policy_step != done_policy):
            checkpoint = write_checkpoint(ckpt_path, learner, meta_base, policy_steps=done_policy)
    finally:
        if own_evaluator and evaluator is not None:
            evaluator.close()

    result = TrainResult(
        mode=mode,
        task=task.name,
        steps=warmup + done_policy,
        policy_steps=done_policy,
        warmup_steps=warmup,
        seconds=time.perf_counter() - t_start,
        policy_seconds=policy_seconds,
        warmup_seconds=warmup_seconds,
        eval_seconds=eval_seconds,
        checkpoint=checkpoint,
        final_eval=records[-1].result if records else None,
        evaluations=tuple(records),
        stop_reason=stop_reason,
        config=config,
        cvae_key=cvae_key,
        final_losses=last_losses,
        learner=learner,
    )
    if out_dir is not None:
        atomic_write_text(Path(out_dir) / "train.json", json.dumps(result.to_dict(), indent=2) + "\n")
    return result
