"""Run results: one (configuration, training seed), one atomic JSON file, and resume.

Each run is written to ``<out>/<task>-<scale>/runs/<name>-seed<s>.json`` with a key over
everything that determines it (:func:`run_key`); :func:`pending_runs` splits the wanted runs into
those with an up-to-date file and the rest, which is all a resume needs.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from autorl._fs import atomic_write_text, sha256_json
from autorl.errors import TrainingError
from autorl.latent import loss_curve_from_history
from autorl.reproduce._plan import ReproducePlan
from autorl.run import RunRecord

__all__ = ["CURVE_POINTS", "RUN_SCHEMA", "RunResult", "pending_runs", "read_run", "run_key", "run_path", "write_run"]

RUN_SCHEMA = 1
"""Version of a run file's layout (part of the run key, so a layout change reruns)."""
CURVE_POINTS = 400
"""Loss-curve points kept per run file (block means of the artifact's history)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class RunResult:
    """What one (configuration, training seed) run produced and cost."""

    name: str
    """Configuration name."""
    seed_index: int
    """Training seed index s (0 … N − 1)."""
    seed: int
    """The CVAE/policy seed actually used (``spec.seed + s``)."""
    run_key: str
    """sha256 over everything that determines this run (the resume check)."""
    eval_seeds: tuple[int, ...]
    per_seed: tuple[float, ...]
    """Mean episode reward of each evaluation seed (the paper's per-seed averages)."""
    episode_rewards: tuple[tuple[float, ...], ...]
    success_rate: float
    cvae_key: str | None
    """Registry key (None for the coupled baseline)."""
    cvae_reused: bool
    """The registry loaded an artifact trained earlier instead of training it."""
    cvae_steps: int
    cvae_seconds: float
    """The CVAE's training cost (recorded by the registry; the warm-up time for the baseline)."""
    cvae_stop_reason: str
    """``plateau``, ``max_steps``, ``fixed``, or ``coupled`` (the baseline's warm-up)."""
    final_recon_loss: float | None
    """Mean reconstruction loss over the last window (None for the coupled baseline)."""
    plateau_checks: tuple[dict[str, Any], ...] = ()
    """Algorithm 2's checks: step, mu_prev, mu_curr, delta, counter."""
    loss_curve: dict[str, Any] = field(default_factory=dict)
    """``{"every": n, "recon": [...]}``: block means of the reconstruction loss."""
    policy_steps: int = 0
    warmup_steps: int = 0
    policy_seconds: float = 0.0
    eval_seconds: float = 0.0
    wall_seconds: float = 0.0
    final_losses: dict[str, float] = field(default_factory=dict)
    finished_at: float = 0.0

    @property
    def reward_mean(self) -> float:
        """Mean of the per-eval-seed means (Appendix A.3)."""
        return float(np.mean(self.per_seed))

    @property
    def reward_std(self) -> float:
        """Population std of the per-eval-seed means (Appendix A.3)."""
        return float(np.std(self.per_seed))

    def recon_tail(self, steps: int) -> float | None:
        """Mean reconstruction loss over (about) the last ``steps`` CVAE updates, from the loss curve.

        Comparable across configurations, unlike :attr:`final_recon_loss`, whose tail is the run's
        own W (and the config's unused default W for ``fixed``). Averages the last
        ``ceil(steps / every)`` blocks of the curve (so the tail is rounded up to whole blocks);
        ``None`` for the coupled baseline or a run without a curve.

        Example:
            >>> r = RunResult(name="fixed", seed_index=0, seed=0, run_key="", eval_seeds=(0,), per_seed=(-1.0,),
            ...     episode_rewards=((-1.0,),), success_rate=1.0, cvae_key="k", cvae_reused=False, cvae_steps=40,
            ...     cvae_seconds=1.0, cvae_stop_reason="fixed", final_recon_loss=0.5,
            ...     loss_curve={"every": 10, "recon": [0.8, 0.6, 0.4, 0.2]})
            >>> [round(r.recon_tail(n), 6) for n in (20, 15, 1000)]
            [0.3, 0.3, 0.5]
        """
        curve = self.loss_curve or {}
        recon, every = curve.get("recon") or [], int(curve.get("every") or 0)
        if self.cvae_key is None or not recon or every < 1 or steps < 1:
            return None
        n = min(len(recon), -(-steps // every))
        return float(np.mean(recon[-n:]))

    @classmethod
    def from_record(cls, record: RunRecord, *, name: str, seed_index: int, run_key: str) -> RunResult:
        """The run file of one executed (configuration, training seed)."""
        tr, ev = record.train, record.final_eval
        if tr is None or ev is None:
            why = record.non_finite or "training ended without an evaluation"
            raise TrainingError(f"{name} seed {seed_index}: {why}")
        c = record.cvae
        meta = c.artifact.metadata if c.artifact is not None else {}
        return cls(
            name=name,
            seed_index=seed_index,
            seed=record.spec.seed,
            run_key=run_key,
            eval_seeds=tuple(ev.seeds),
            per_seed=tuple(float(x) for x in ev.per_seed),
            episode_rewards=tuple(tuple(float(x) for x in row) for row in ev.episode_rewards),
            success_rate=ev.success_rate,
            cvae_key=c.key,
            cvae_reused=c.reused,
            cvae_steps=c.steps,
            cvae_seconds=c.seconds,
            cvae_stop_reason=c.stop_reason,
            final_recon_loss=c.final_recon_loss,
            plateau_checks=tuple(
                {k: chk.get(k) for k in ("step", "mu_prev", "mu_curr", "delta", "counter")}
                for chk in meta.get("plateau_checks", [])
            ),
            loss_curve=(
                {}
                if c.artifact is None
                else loss_curve_from_history(meta.get("loss_history", {}), max_points=CURVE_POINTS).to_dict()
            ),
            policy_steps=tr.policy_steps,
            warmup_steps=tr.warmup_steps,
            policy_seconds=tr.policy_seconds,
            eval_seconds=tr.eval_seconds,
            wall_seconds=record.wall_seconds,
            final_losses=dict(tr.final_losses),
            finished_at=time.time(),
        )

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["schema"] = RUN_SCHEMA
        d["eval_seeds"] = list(self.eval_seeds)
        d["per_seed"] = list(self.per_seed)
        d["episode_rewards"] = [list(r) for r in self.episode_rewards]
        d["plateau_checks"] = [dict(c) for c in self.plateau_checks]
        d["reward_mean"] = self.reward_mean
        d["reward_std"] = self.reward_std
        return _finite(d)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunResult:
        d = dict(data)
        if d.pop("schema", None) != RUN_SCHEMA:
            raise ValueError("run file schema mismatch")
        d.pop("reward_mean", None)
        d.pop("reward_std", None)
        d["eval_seeds"] = tuple(int(x) for x in d["eval_seeds"])
        d["per_seed"] = tuple(_float(x) for x in d["per_seed"])
        d["episode_rewards"] = tuple(tuple(_float(x) for x in r) for r in d["episode_rewards"])
        d["plateau_checks"] = tuple(dict(c) for c in d.get("plateau_checks", ()))
        return cls(**d)


def _float(x: Any) -> float:
    """A JSON number back to float (``null``, written for NaN, becomes NaN)."""
    return float("nan") if x is None else float(x)


def _finite(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf become None, tuples become lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj


def run_path(out_dir: str | os.PathLike[str], name: str, seed_index: int) -> Path:
    """``<out_dir>/runs/<name>-seed<s>.json``."""
    return Path(out_dir) / "runs" / f"{name}-seed{seed_index}.json"


def write_run(out_dir: str | os.PathLike[str], run: RunResult) -> Path:
    """Write ``run`` atomically (temp file + rename: an interrupted write leaves no file)."""
    path = run_path(out_dir, run.name, run.seed_index)
    atomic_write_text(path, json.dumps(run.to_dict(), indent=1) + "\n")
    return path


def read_run(
    out_dir: str | os.PathLike[str], name: str, seed_index: int, *, run_key: str | None = None
) -> RunResult | None:
    """The finished run, or None when missing, unreadable, or made with a different ``run_key``."""
    path = run_path(out_dir, name, seed_index)
    try:
        run = RunResult.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, TypeError, KeyError):
        return None
    if run_key is not None and run.run_key != run_key:
        return None
    return run


def run_key(plan: ReproducePlan, name: str, s: int, *, dataset_fingerprint: str, subset_key: str) -> str:
    """Key of one run over everything that determines it (what a resume compares)."""
    c = plan.configuration(name)
    doc = {
        "schema": RUN_SCHEMA,
        "task": plan.task,
        "configuration": c.to_dict(),
        "seed": plan.train_seed(s),
        "total_steps": plan.total_steps,
        "policy_steps": plan.policy_steps,
        "warmup_fraction": plan.warmup_fraction,
        "policy": plan.policy,
        "cvae": plan.cvae,
        "evaluation": plan.evaluation,
        "eval_every": plan.eval_every,
        "dataset": dataset_fingerprint,
        "subset": None if c.kind == "coupled" else subset_key,
    }
    return sha256_json(_finite(doc))


def pending_runs(
    out_dir: str | os.PathLike[str], keys: Mapping[tuple[str, int], str]
) -> tuple[dict[tuple[str, int], RunResult], list[tuple[str, int]]]:
    """Split ``{(name, s): run_key}`` into finished runs (file with the same key) and the rest.

    Example:
        >>> done, todo = pending_runs("/nonexistent", {("baseline", 0): "k"})
        >>> done, todo
        ({}, [('baseline', 0)])
    """
    done: dict[tuple[str, int], RunResult] = {}
    todo: list[tuple[str, int]] = []
    for (name, s), key in keys.items():
        run = read_run(out_dir, name, s, run_key=key)
        if run is None:
            todo.append((name, s))
        else:
            done[(name, s)] = run
    return done, todo
