"""Policy checkpoints: the ``checkpoint.zip`` format :func:`~autorl.policy.train_policy` writes, and
its readers (:func:`load_policy`, :func:`evaluate_checkpoint`), which read exported ``.d3`` files too.

**Checkpoint format** (``checkpoint.zip``, one file replaced atomically): ``policy.json``
(schema version, mode, task, :class:`PolicyConfig`, CVAE architecture, warm-up, CVAE key,
steps, dataset fingerprint, versions) and ``model.pt`` (d3rlpy's ``save_model`` bytes: every
module and optimiser ``state_dict``). ``unzip -p checkpoint.zip policy.json`` shows what a
checkpoint is. ``model.pt`` is read with ``torch.load(..., weights_only=True)`` (never through
d3rlpy's loader, which a ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` environment makes unpickle
anything), so a crafted checkpoint is refused before any of it runs.

**Exported policies** (``policy.d3``): d3rlpy's own format (``d3rlpy.load_learnable`` reads
it), read here by :func:`autorl.policy.load_d3` (plain-data pickle, weights-only tensors). A
``.d3`` does not record its task or :class:`PolicyConfig`; :func:`load_policy` takes them from
the ``model_card.json`` beside it when that card names the file, and ``evaluate_checkpoint``
otherwise needs ``task=``.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from autorl._fs import atomic_path
from autorl.errors import ConfigError, TrainingError
from autorl.latent._artifact import CVAEArchitecture
from autorl.policy._config import CoupledCVAEConfig, EvaluationConfig, PolicyConfig
from autorl.policy._d3rlpy import PLASLearner, build_plas, load_d3
from autorl.policy._evaluate import EvaluationResult, PolicyEvaluator

__all__ = [
    "CHECKPOINT_NAME",
    "CHECKPOINT_SCHEMA_VERSION",
    "D3_NAME",
    "MODEL_CARD_NAME",
    "CheckpointInfo",
    "TrainedPolicy",
    "evaluate_checkpoint",
    "load_policy",
    "write_checkpoint",
]

CHECKPOINT_NAME = "checkpoint.zip"
"""File name of the checkpoint inside a training run's ``out_dir``."""
CHECKPOINT_SCHEMA_VERSION = 1
"""Version of ``policy.json`` inside a checkpoint."""
D3_NAME = "policy.d3"
"""File name of an exported policy (d3rlpy's ``.d3`` format) in an export directory."""
MODEL_CARD_NAME = "model_card.json"
"""The JSON beside an exported ``policy.d3``: task, config, CVAE, scores, versions."""

Mode = Literal["decoupled", "coupled"]


def _versions() -> dict[str, str]:
    import d3rlpy
    import torch

    from autorl import __version__

    return {"autorl": __version__, "d3rlpy": str(d3rlpy.__version__), "torch": str(torch.__version__)}


def write_checkpoint(path: Path, learner: PLASLearner, meta_base: dict[str, Any], *, policy_steps: int) -> str:
    """Write ``checkpoint.zip`` atomically: ``policy.json`` (``meta_base`` plus schema, steps, versions) and ``model.pt``."""
    meta = {
        "format": "autorl-policy-checkpoint",
        "schema": CHECKPOINT_SCHEMA_VERSION,
        **meta_base,
        "grad_step": learner.grad_step,
        "policy_steps": policy_steps,
        "versions": _versions(),
    }
    model = learner.save_state()
    with atomic_path(path, suffix=".zip") as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("policy.json", json.dumps(meta, indent=2, sort_keys=True))
        zf.writestr("model.pt", model)
    return str(path)


@dataclass(frozen=True, kw_only=True)
class CheckpointInfo:
    """``policy.json`` of a checkpoint (or the model card of a ``.d3``): what the policy is and how it was trained."""

    path: str
    mode: Mode
    task: str | None
    """The task it was trained on (``None``: a ``.d3`` without a model card)."""
    config: PolicyConfig | None
    """Its hyperparameters (``None``: a ``.d3`` without a model card)."""
    architecture: CVAEArchitecture
    warmup_steps: int
    coupled: CoupledCVAEConfig | None
    cvae_key: str | None
    grad_step: int
    policy_steps: int
    dataset_fingerprint: str | None
    seed: int
    versions: dict[str, str]
    format: Literal["checkpoint", "d3"] = "checkpoint"
    """``checkpoint``: autorl's ``checkpoint.zip``; ``d3``: d3rlpy's ``.d3`` file."""


def _resolve_checkpoint(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME if (p / CHECKPOINT_NAME).exists() or not (p / D3_NAME).exists() else p / D3_NAME
    if not p.is_file():
        raise TrainingError(
            f"{path}: no such checkpoint (expected a {CHECKPOINT_NAME}, an exported .d3, or the directory holding one)"
        )
    return p


def _is_d3(p: Path) -> bool:
    """A ``.d3`` file (by name; a checkpoint is a zip, a ``.d3`` a pickle)."""
    return p.suffix == ".d3"


def _d3_info(p: Path, learner: PLASLearner) -> CheckpointInfo:
    """The info of an exported ``.d3``: from the ``model_card.json`` beside it when it names this file."""
    card: dict[str, Any] = {}
    card_path = p.parent / MODEL_CARD_NAME
    if card_path.is_file():
        try:
            loaded = json.loads(card_path.read_text(encoding="utf-8"))
        except (ValueError, OSError) as exc:
            raise TrainingError(f"{card_path}: unreadable model card ({exc})") from None
        if isinstance(loaded, dict) and (loaded.get("files") or {}).get("policy") == p.name:
            card = loaded
    try:
        policy = card.get("policy") or {}
        config = PolicyConfig.from_dict(policy["config"]) if policy.get("config") is not None else None
        return CheckpointInfo(
            path=str(p),
            mode=learner.mode,
            task=None if card.get("task") is None else str(card["task"]),
            config=config,
            architecture=learner.architecture,
            warmup_steps=learner.warmup_steps,
            coupled=None,
            cvae_key=(card.get("cvae") or {}).get("key"),
            grad_step=int(policy.get("policy_steps") or 0),
            policy_steps=int(policy.get("policy_steps") or 0),
            dataset_fingerprint=(card.get("dataset") or {}).get("fingerprint"),
            seed=int(policy.get("seed") or 0),
            versions=dict(card.get("versions") or {}),
            format="d3",
        )
    except (KeyError, TypeError, ValueError, AttributeError, ConfigError) as exc:
        raise TrainingError(f"{card_path}: malformed model card ({exc})") from None


def _read_checkpoint(path: str | os.PathLike[str]) -> tuple[CheckpointInfo, bytes]:
    p = _resolve_checkpoint(path)
    try:
        with zipfile.ZipFile(p) as zf:
            meta = json.loads(zf.read("policy.json"))
            model = zf.read("model.pt")
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as exc:
        raise TrainingError(f"{p}: not a readable autorl policy checkpoint ({exc})") from None
    if meta.get("format") != "autorl-policy-checkpoint" or meta.get("schema") != CHECKPOINT_SCHEMA_VERSION:
        raise TrainingError(
            f"{p}: unsupported checkpoint (format {meta.get('format')!r}, schema {meta.get('schema')!r}; "
            f"this autorl reads schema {CHECKPOINT_SCHEMA_VERSION})"
        )
    try:
        info = CheckpointInfo(
            path=str(p),
            mode=meta["mode"],
            task=str(meta["task"]),
            config=PolicyConfig.from_dict(meta["config"]),
            architecture=CVAEArchitecture.from_dict(meta["architecture"]),
            warmup_steps=int(meta["warmup_steps"]),
            coupled=None if meta.get("coupled") is None else CoupledCVAEConfig.from_dict(meta["coupled"]),
            cvae_key=meta.get("cvae_key"),
            grad_step=int(meta["grad_step"]),
            policy_steps=int(meta["policy_steps"]),
            dataset_fingerprint=meta.get("dataset_fingerprint"),
            seed=int(meta.get("seed", 0)),
            versions=dict(meta.get("versions", {})),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise TrainingError(f"{p}: malformed policy.json ({exc})") from None
    return info, model


@dataclass(eq=False)
class TrainedPolicy:
    """A policy loaded from a checkpoint; calling it maps flat states to clipped actions."""

    info: CheckpointInfo
    learner: PLASLearner

    def __call__(self, observations: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        return self.learner.predict(observations)

    predict = __call__


def load_policy(path: str | os.PathLike[str], *, device: str = "cpu:0") -> TrainedPolicy:
    """Rebuild the PLAS saved by :func:`train_policy` (a ``checkpoint.zip`` or its directory) or
    exported by ``autorl export`` (a ``policy.d3`` or its directory; see the module docstring).

    Raises:
        TrainingError: missing, unreadable or incompatible checkpoint.
    """
    p = _resolve_checkpoint(path)
    if _is_d3(p):
        learner = load_d3(p, device=device)
        return TrainedPolicy(info=_d3_info(p, learner), learner=learner)
    info, model = _read_checkpoint(p)
    assert info.config is not None  # policy.json always holds it
    c = info.coupled
    learner = build_plas(
        info.config,
        mode=info.mode,
        architecture=info.architecture,
        warmup_steps=info.warmup_steps,
        imitator_learning_rate=c.learning_rate if c is not None else 0.0,
        beta=c.beta if c is not None else 0.5,
        seed=info.seed,
        device=device,
    )
    try:
        learner.load_state(model, source=f"{info.path}: model.pt")
    except (RuntimeError, KeyError, ValueError) as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise TrainingError(f"{info.path}: model.pt does not match policy.json ({reason})") from None
    learner.set_grad_step(info.grad_step)
    return TrainedPolicy(info=info, learner=learner)


def evaluate_checkpoint(
    path: str | os.PathLike[str],
    *,
    task: str | None = None,
    evaluation: EvaluationConfig | None = None,
) -> EvaluationResult:
    """Load a checkpoint (or an exported ``.d3``) and run the evaluation protocol on ``task``
    (default: its own task; a ``.d3`` without a model card needs ``task``).

    Raises:
        TrainingError: the checkpoint cannot be loaded, its task is unknown, or its state width
            differs from the task's.
    """
    from autorl.data import resolve_task

    policy = load_policy(path)
    name = task or policy.info.task
    if name is None:
        raise TrainingError(
            f"{policy.info.path}: a .d3 file does not record its task and no {MODEL_CARD_NAME} beside it names "
            "this file; pass the task (--task)"
        )
    spec = resolve_task(name)
    if spec.state_size != policy.info.architecture.observation_size:
        raise TrainingError(
            f"checkpoint {policy.info.path} was trained on {policy.info.task or 'another task'} "
            f"(state width {policy.info.architecture.observation_size}); {spec.name} has state width {spec.state_size}"
        )
    with PolicyEvaluator(spec, evaluation) as ev:
        return ev.evaluate(policy)
