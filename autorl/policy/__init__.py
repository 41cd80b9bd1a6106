"""Stage 2 of PLASDecoupledCVAE: PLAS on a frozen latent space, the coupled baseline, evaluation.

* :class:`PolicyConfig` — the actor/critic hyperparameters (the HPO search space; field names
  are Optuna parameter names); :func:`to_plas_config` — its one mapping onto d3rlpy's PLAS.
* :func:`train_policy` — Algorithm 2, lines 15–23: the decoupled PLAS (``latent=`` a frozen
  :class:`~autorl.latent.CVAEArtifact`) or the coupled baseline (``latent=``
  :class:`CoupledCVAEConfig`), with periodic evaluation, a stop callback and checkpoints.
* :class:`PolicyEvaluator` / :func:`evaluate_policy` — Appendix A.3's 10 seeds × 10 episodes
  in one vector env, episodes ending as in the dataset (success after ≥ 2 steps, or the limit).
* :class:`OfflineEvaluator` / :func:`fqe_score` — d3rlpy FQE on held-out episodes (off-policy
  selection without a simulator), with the env evaluation beside it when there is one.
* :func:`load_policy` / :func:`evaluate_checkpoint` — read a checkpoint back.

Example:
    >>> from autorl.data import make_synthetic_dataset
    >>> from autorl.policy import CoupledCVAEConfig, PolicyConfig, train_policy
    >>> ds = make_synthetic_dataset(n_episodes=4)
    >>> r = train_policy(ds, latent=CoupledCVAEConfig(), config=PolicyConfig(batch_size=32),
    ...                  steps=4, final_eval=False)
    >>> r.steps
    4
"""

from __future__ import annotations

from autorl.policy._batched import GROUP_FIELDS, BatchedPLAS, MemberLosses, batch_group
from autorl.policy._checkpoint import CHECKPOINT_NAME, CheckpointInfo, TrainedPolicy, evaluate_checkpoint, load_policy
from autorl.policy._config import (
    CONFIG_SCHEMA_VERSION,
    CoupledCVAEConfig,
    EvaluationConfig,
    PolicyConfig,
)
from autorl.policy._d3rlpy import (
    ACTION_HIGH,
    ACTION_LOW,
    PLASLearner,
    TransitionSampler,
    build_coupled,
    build_decoupled,
    expected_architecture,
    to_plas_config,
)
from autorl.policy._evaluate import (
    ActFn,
    EvaluationResult,
    Evaluator,
    MemberActFn,
    PolicyEvaluator,
    default_n_envs,
    episode_reset_seed,
    evaluate_policy,
    usable_cores,
)
from autorl.policy._ope import OfflineEvaluator, OPEConfig, OPEResult, fqe_score
from autorl.policy._precision import Precision, PrecisionChoice, measure_policy_step_seconds, resolve_precision
from autorl.policy._train import EvalCallback, EvaluationRecord, TrainResult, train_policy

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "CHECKPOINT_NAME",
    "CONFIG_SCHEMA_VERSION",
    "GROUP_FIELDS",
    "ActFn",
    "BatchedPLAS",
    "CheckpointInfo",
    "CoupledCVAEConfig",
    "EvalCallback",
    "EvaluationConfig",
    "EvaluationRecord",
    "EvaluationResult",
    "Evaluator",
    "MemberActFn",
    "MemberLosses",
    "OPEConfig",
    "OPEResult",
    "OfflineEvaluator",
    "PLASLearner",
    "PolicyConfig",
    "PolicyEvaluator",
    "Precision",
    "PrecisionChoice",
    "TrainResult",
    "TrainedPolicy",
    "TransitionSampler",
    "batch_group",
    "build_coupled",
    "build_decoupled",
    "default_n_envs",
    "episode_reset_seed",
    "evaluate_checkpoint",
    "evaluate_policy",
    "expected_architecture",
    "fqe_score",
    "load_policy",
    "measure_policy_step_seconds",
    "resolve_precision",
    "to_plas_config",
    "train_policy",
    "usable_cores",
]
