"""Executing K decoupled runs at once: continuous batching on one :class:`~autorl.policy.BatchedPLAS`.

:class:`BatchedRunner` is the second way the run layer executes :class:`~autorl.run.RunSpec` s
(DESIGN.md §7). Members are added at evaluation boundaries (their CVAE prepared exactly as
:func:`~autorl.run.run` prepares it, by :func:`~autorl.run.prepare_cvae`); :meth:`advance`
trains every live member to its next evaluation boundary in one vectorised update per step,
evaluates all due members in one vector env with one batched forward per step
(:meth:`~autorl.policy.PolicyEvaluator.evaluate_members`), hands each result to the member's
``on_eval`` (a study reports and prunes there) and returns the :class:`~autorl.run.RunRecord`
of every member that finished, stopped or hit a NaN loss. A freed slot is refilled by the next
:meth:`add`, so every live member's step count stays a multiple of ``eval_every``.

Members must share the batch's architecture and batch size (:func:`~autorl.policy.batch_group`),
the CVAE architecture, the dataset and the schedule (steps, ``eval_every``, evaluation
protocol); :meth:`fits` says whether a run does. Wall time is shared out: each training step's
seconds are split equally among the members it trained, each evaluation's among the members
it evaluated, so the ledger's per-trial seconds add up to the worker's wall time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from autorl.data import OfflineDataset
from autorl.errors import TrainingError
from autorl.latent import CVAEConfig
from autorl.policy import (
    BatchedPLAS,
    EvalCallback,
    EvaluationRecord,
    EvaluationResult,
    Evaluator,
    Precision,
    PrecisionChoice,
    TrainResult,
    batch_group,
    measure_policy_step_seconds,
    resolve_precision,
)
from autorl.run._run import CVAEUse, RunRecord
from autorl.run._spec import RunSpec

__all__ = ["BatchedRunner"]


@dataclass(eq=False)
class _Member:
    spec: RunSpec
    cvae: CVAEUse
    distill_seconds: float
    on_eval: EvalCallback | None
    started: float = field(default_factory=time.perf_counter)
    policy_seconds: float = 0.0
    eval_seconds: float = 0.0
    evaluations: list[EvaluationRecord] = field(default_factory=list)
    loss_sums: dict[str, float] = field(default_factory=dict)
    loss_count: int = 0
    last_losses: dict[str, float] = field(default_factory=dict)

    def add_losses(self, critic: float, actor: float) -> None:
        self.loss_sums["loss/critic"] = self.loss_sums.get("loss/critic", 0.0) + critic
        self.loss_sums["loss/actor"] = self.loss_sums.get("loss/actor", 0.0) + actor
        self.loss_count += 1

    def pop_losses(self) -> dict[str, float]:
        if self.loss_count:
            self.last_losses = {k: v / self.loss_count for k, v in self.loss_sums.items()}
        self.loss_sums, self.loss_count = {}, 0
        return self.last_losses


class BatchedRunner:
    """Up to ``slots`` decoupled runs trained together on one dataset (continuous batching).

    Args:
        dataset: D_full, loaded (every member's ``spec.dataset`` must be this file).
        fingerprint: its fingerprint (recorded in each run's record).
        slots: K, members trained at once.
        evaluator: the evaluator of the batch's task and protocol; it should be built with
            ``members=slots`` so that its envs fit K × n_total episodes.
        device: torch device of the batch.
        precision: ``auto``, ``fp32`` or ``bf16`` (see :class:`~autorl.policy.BatchedPLAS`); resolved
            here, so :attr:`precision` is the arithmetic in use.
    """

    def __init__(
        self,
        dataset: OfflineDataset,
        *,
        fingerprint: str,
        slots: int,
        evaluator: Evaluator,
        device: str = "cpu",
        precision: PrecisionChoice = "fp32",
    ) -> None:
        self.dataset = dataset
        self.fingerprint = fingerprint
        self.slots = slots
        self.evaluator = evaluator
        self.device = device
        self.precision: Precision = resolve_precision(precision, device)
        self._plas: BatchedPLAS | None = None
        self._members: dict[int, _Member] = {}
        self._schedule: tuple[Any, ...] | None = None
        self._reference: dict[Any, float] = {}
        """Seconds per step of stock single-trial PLAS, per batch group (measured once each)."""

    # -- membership ------------------------------------------------------------------------------
    @property
    def live(self) -> int:
        """Members being trained."""
        return len(self._members)

    def free_slots(self) -> int:
        return self.slots - len(self._members)

    def _key(self, spec: RunSpec, cvae: CVAEUse) -> tuple[Any, ...]:
        arch = cvae.artifact.architecture if cvae.artifact is not None else None
        return (
            batch_group(spec.policy),
            None if arch is None else arch.to_dict(),
            spec.dataset.path,
            spec.steps,
            spec.eval_every,
            spec.evaluation,
        )

    def fits(self, spec: RunSpec, cvae: CVAEUse) -> bool:
        """Whether ``spec`` can join now: a free slot, decoupled, and the batch's shapes and schedule.

        An empty runner takes any decoupled run (it adopts that run's group).
        """
        if not isinstance(spec.cvae, CVAEConfig) or cvae.artifact is None or self.free_slots() == 0:
            return False
        return not self._members or self._key(spec, cvae) == self._schedule

    def add(
        self, spec: RunSpec, cvae: CVAEUse, *, distill_seconds: float = 0.0, on_eval: EvalCallback | None = None
    ) -> int:
        """Start ``spec`` in a free slot (its CVAE from :func:`~autorl.run.prepare_cvae`); returns the slot."""
        if not self.fits(spec, cvae):
            raise TrainingError("this run does not fit the batch (its group, CVAE architecture or schedule differs)")
        assert cvae.artifact is not None
        if not self._members:
            self._schedule = self._key(spec, cvae)
            if self._plas is None or batch_group(self._plas.group) != batch_group(spec.policy):
                self._plas = BatchedPLAS(
                    self.dataset,
                    architecture=cvae.artifact.architecture,
                    group=spec.policy,
                    slots=self.slots,
                    device=self.device,
                    precision=self.precision,
                )
        assert self._plas is not None
        group = batch_group(spec.policy)
        if group not in self._reference:  # what the ledger prices a coupled equivalent with
            self._reference[group] = measure_policy_step_seconds(self.dataset, spec.policy, cvae.artifact)
        slot = self._plas.free_slots()[0]
        self._plas.set_member(slot, config=spec.policy, artifact=cvae.artifact, seed=spec.seed)
        self._members[slot] = _Member(spec=spec, cvae=cvae, distill_seconds=distill_seconds, on_eval=on_eval)
        return slot

    # -- training --------------------------------------------------------------------------------
    def advance(self) -> list[tuple[int, RunRecord]]:
        """Train every member to its next evaluation boundary, evaluate, and return who finished.

        Returns ``(slot, record)`` for members that ran all their steps, were stopped by their
        ``on_eval``, or hit a NaN/inf loss; their slots are free again.
        """
        plas = self._plas
        if plas is None or not self._members:
            return []
        done: list[tuple[int, RunRecord]] = []
        steps = {s: m.spec.steps for s, m in self._members.items()}
        every = {s: m.spec.eval_every or m.spec.steps for s, m in self._members.items()}
        todo = min(
            min(every[s] - int(plas.policy_steps[s]) % every[s], steps[s] - int(plas.policy_steps[s]))
            for s in self._members
        )
        for _ in range(todo):
            t = time.perf_counter()
            losses = plas.update()
            share = (time.perf_counter() - t) / len(self._members)
            for s in list(self._members):
                m = self._members[s]
                m.policy_seconds += share
                c, a = float(losses.critic[s]), float(losses.actor[s])
                if not (np.isfinite(c) and np.isfinite(a)):
                    step = int(plas.policy_steps[s])
                    why = "critic" if not np.isfinite(c) else "actor"
                    done.append(
                        (
                            s,
                            self._finish(
                                s, non_finite=f"loss/{why} became {c if why == 'critic' else a} at policy step {step}"
                            ),
                        )
                    )
                    continue
                m.add_losses(c, a)
            if not self._members:
                return done
        due = [s for s in self._members if plas.policy_steps[s] % every[s] == 0 or plas.policy_steps[s] >= steps[s]]
        if not due:
            return done
        results = self._evaluate(due)
        for s, result in zip(due, results, strict=True):
            m = self._members[s]
            step = int(plas.policy_steps[s])
            m.evaluations.append(EvaluationRecord(policy_step=step, step=step, result=result, losses=m.pop_losses()))
            stop = bool(m.on_eval(step, result)) if m.on_eval is not None else False
            if step >= steps[s]:
                done.append((s, self._finish(s, stop_reason="steps")))
            elif stop:
                done.append((s, self._finish(s, stop_reason="callback")))
        return done

    def stop(self, slot: int) -> RunRecord:
        """Stop a live member now (between :meth:`advance` calls; e.g. the other seeds of a pruned
        trial): its record, stopped as by its ``on_eval``; the slot is free again."""
        if slot not in self._members:
            raise TrainingError(f"slot {slot} holds no live member")
        return self._finish(slot, stop_reason="callback")

    def _evaluate(self, slots: list[int]) -> list[EvaluationResult]:
        assert self._plas is not None
        plas = self._plas
        index = np.asarray(slots, dtype=np.int64)

        def act(states: np.ndarray, members: np.ndarray) -> np.ndarray:
            actions = plas.predict(states)  # (K, n, act): every slot on every row, one forward
            rows = index[np.clip(members, 0, None)]
            out: np.ndarray = actions[rows, np.arange(len(states))]
            out[members < 0] = 0.0
            return out

        t = time.perf_counter()
        results = self.evaluator.evaluate_members(act, len(slots))
        share = (time.perf_counter() - t) / len(slots)
        for s in slots:
            self._members[s].eval_seconds += share
        return results

    def export(self, slot: int) -> Any:
        """A live member as a stock decoupled PLAS learner (see :meth:`BatchedPLAS.export_member`)."""
        assert self._plas is not None
        return self._plas.export_member(slot)

    def _finish(self, slot: int, *, stop_reason: str = "steps", non_finite: str | None = None) -> RunRecord:
        assert self._plas is not None
        m = self._members.pop(slot)
        policy_steps = int(self._plas.policy_steps[slot])
        # only a run that trained all its steps can be kept (a stopped/pruned one keeps nothing):
        # exporting builds a whole d3rlpy PLAS, so it is not done for the others
        learner = self._plas.export_member(slot) if non_finite is None and stop_reason == "steps" else None
        self._plas.clear_member(slot)
        if not self._members:
            self._schedule = None
        wall = time.perf_counter() - m.started
        train = None
        if non_finite is None:
            train = TrainResult(
                mode="decoupled",
                task=self.dataset.task.name,
                steps=policy_steps,
                policy_steps=policy_steps,
                warmup_steps=0,
                seconds=wall,
                policy_seconds=m.policy_seconds,
                warmup_seconds=0.0,
                eval_seconds=m.eval_seconds,
                checkpoint=None,
                final_eval=m.evaluations[-1].result if m.evaluations else None,
                evaluations=tuple(m.evaluations),
                stop_reason="callback" if stop_reason == "callback" else "steps",
                config=m.spec.policy,
                cvae_key=m.cvae.key,
                final_losses=m.pop_losses(),
                learner=learner,
            )
        return RunRecord(
            spec=m.spec,
            dataset_fingerprint=self.fingerprint,
            cvae=m.cvae,
            distill_seconds=m.distill_seconds,
            train=train,
            non_finite=non_finite,
            wall_seconds=wall,
            reference_step_seconds=self._reference.get(batch_group(m.spec.policy)),
            extra={"batched": True, "slot": slot},
        )
