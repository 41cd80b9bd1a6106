"""The medium-expert rule of the ``ddpg-her`` family (Section 4.2).

This module owns the choice of the medium-expert, the "saved model of 60-70% of the expert
training time": :func:`select_medium_checkpoint`, a pure function of the manifest's
:class:`CheckpointRecord` list and the expert's record, and its answer :class:`MediumChoice`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from autorl.errors import TrainingError

__all__ = ["CheckpointRecord", "MediumChoice", "select_medium_checkpoint"]


@dataclass(frozen=True, kw_only=True)
class CheckpointRecord:
    """One saved model, as listed in the manifest."""

    file: str
    """Path relative to ``out_dir`` (``checkpoints/ckpt_0000010000.zip``)."""
    timesteps: int
    """SB3 ``num_timesteps`` when it was saved."""
    wall_seconds: float
    """Cumulative training wall seconds when it was saved."""
    eval_success: float | None
    """Success rate of an evaluation of this very model; ``None`` when it fell between
    evaluations (the chosen medium-expert is evaluated afterwards)."""
    kind: Literal["periodic", "expert", "interrupt", "final"] = "periodic"
    """Why it was saved: the cadence, the expert, Ctrl-C, or the timestep cap."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CheckpointRecord:
        return cls(
            file=str(data["file"]),
            timesteps=int(data["timesteps"]),
            wall_seconds=float(data["wall_seconds"]),
            eval_success=None if data.get("eval_success") is None else float(data["eval_success"]),
            kind=data.get("kind", "periodic"),
        )


@dataclass(frozen=True, kw_only=True)
class MediumChoice:
    """The medium-expert picked by :func:`select_medium_checkpoint`."""

    checkpoint: CheckpointRecord
    """The chosen checkpoint."""
    fraction: float
    """Its training time as a fraction of the expert's."""
    in_window: bool
    """Whether ``fraction`` lies in the window; ``False`` means the nearest was taken instead."""


def select_medium_checkpoint(
    checkpoints: Sequence[CheckpointRecord],
    expert: CheckpointRecord,
    *,
    window: tuple[float, float] = (0.6, 0.7),
    target: float = 0.65,
    basis: Literal["wall_seconds", "timesteps"] = "wall_seconds",
) -> MediumChoice:
    """Pick the medium-expert: "saved model of 60-70% of the expert training time" (Section 4.2).

    Candidates are the checkpoints saved strictly before the expert (fewer timesteps). Each
    gets ``fraction = time(checkpoint) / time(expert)`` where time is ``basis``. Among those
    with a fraction inside ``window`` (inclusive) the one nearest ``target`` wins; when none
    is inside, the one nearest ``target`` overall wins with ``in_window=False`` (the caller
    warns). Ties go to the earlier checkpoint. Pure: no files, no clock.

    Args:
        checkpoints: the manifest's checkpoints (any order; may include the expert).
        expert: the expert checkpoint.
        window: inclusive [low, high] of acceptable fractions.
        target: preferred fraction.
        basis: ``wall_seconds`` (the paper's "training time") or ``timesteps``.

    Raises:
        TrainingError: no checkpoint precedes the expert, or the expert's time is not positive.

    Example:
        >>> ck = [CheckpointRecord(file=f"c{t}.zip", timesteps=t, wall_seconds=t / 10, eval_success=0.0)
        ...       for t in (1000, 2000, 3000, 4000)]
        >>> expert = CheckpointRecord(file="e.zip", timesteps=5000, wall_seconds=500.0, eval_success=0.95)
        >>> select_medium_checkpoint(ck, expert, basis="timesteps").checkpoint.timesteps
        3000
    """

    def time_of(c: CheckpointRecord) -> float:
        return float(c.timesteps) if basis == "timesteps" else c.wall_seconds

    total = time_of(expert)
    if not total > 0:
        raise TrainingError(f"expert checkpoint {expert.file} has non-positive {basis} ({total})")
    candidates = [c for c in checkpoints if c.timesteps < expert.timesteps]
    if not candidates:
        raise TrainingError(
            f"no checkpoint precedes the expert {expert.file} ({expert.timesteps} timesteps); "
            "train again in a fresh out_dir with a lower checkpoint_every"
        )
    lo, hi = window
    # distances rounded so that float noise (0.7 - 0.65 vs 0.65 - 0.6) cannot break a tie
    scored = sorted(
        ((time_of(c) / total, c) for c in candidates), key=lambda p: (round(abs(p[0] - target), 9), p[1].timesteps)
    )
    inside = [p for p in scored if lo - 1e-9 <= p[0] <= hi + 1e-9]
    fraction, chosen = (inside or scored)[0]
    return MediumChoice(checkpoint=chosen, fraction=fraction, in_window=bool(inside))
