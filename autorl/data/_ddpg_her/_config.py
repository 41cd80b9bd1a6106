"""Training settings of the ``ddpg-her`` family: :class:`DDPGHERConfig` and its per-task presets.

This module owns what a training run is configured with: the paper's DDPG + HER settings
(Section 4.2, "Training configuration") on top of SB3's defaults, their validation, the
per-task caps and cadences that fill ``None`` fields (:meth:`DDPGHERConfig.resolve`), and the
config's plain-JSON form stored in the manifest.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from autorl.data._tasks import FetchTask, resolve_task
from autorl.errors import TrainingError

__all__ = ["CONFIG_SCHEMA", "DDPGHERConfig"]

CONFIG_SCHEMA = 1


@dataclass(frozen=True, kw_only=True)
class _TaskPreset:
    total_timesteps: int
    eval_every: int
    checkpoint_every: int
    resume_every: int


# Caps are generous upper bounds, not predictions. Checkpoints must be dense enough that one
# falls in the medium-expert window, i.e. well under 10% of the expert's training time apart
# (Reach's expert arrives after ~9k timesteps here, so every 500).
_PRESETS: dict[str, _TaskPreset] = {
    "FetchReachDense": _TaskPreset(
        total_timesteps=100_000, eval_every=1_000, checkpoint_every=500, resume_every=10_000
    ),
    "FetchPushDense": _TaskPreset(
        total_timesteps=3_000_000, eval_every=20_000, checkpoint_every=10_000, resume_every=200_000
    ),
    "FetchPickAndPlaceDense": _TaskPreset(
        total_timesteps=3_000_000, eval_every=20_000, checkpoint_every=10_000, resume_every=200_000
    ),
    "FetchSlideDense": _TaskPreset(
        total_timesteps=5_000_000, eval_every=20_000, checkpoint_every=10_000, resume_every=200_000
    ),
}


@dataclass(frozen=True, kw_only=True)
class DDPGHERConfig:
    """DDPG + HER training settings (Section 4.2, "Training configuration").

    Fields left ``None`` are filled per task by :meth:`resolve` (``total_timesteps``,
    ``eval_every``, ``checkpoint_every``, ``resume_every``); the manifest stores the resolved
    config. Defaults are the paper's settings and SB3's defaults (see :mod:`autorl.data._ddpg_her`
    for the one change, ``learning_starts``).

    Example:
        >>> cfg = DDPGHERConfig(seed=1).resolve("FetchReachDense")
        >>> cfg.total_timesteps, cfg.eval_every, cfg.n_envs
        (100000, 1000, 4)
    """

    total_timesteps: int | None = None
    """Cap on training timesteps (summed over envs). ``None``: per task (Reach 1e5, Push and
    PickAndPlace 3e6, Slide 5e6). Raising it on a rerun continues a capped run."""
    target_success: float = 0.9
    """The expert is the first evaluated model whose success rate is strictly above this
    ("success rate > 90%")."""
    require_target: bool = True
    """At the cap without reaching the target: ``True`` raises :class:`TrainingError` (state kept,
    rerun with a larger cap to continue); ``False`` returns a result flagged
    ``reached_target=False`` whose "expert" is the last checkpoint (the policy trained for the
    whole budget, so the medium-expert is still 60-70% of its training time)."""
    learning_rate: float = 3e-4
    """Adam learning rate of actor and critic (paper: 0.0003)."""
    n_envs: int = 4
    """Vectorised training envs (paper: four)."""
    vec_env: Literal["dummy", "subproc"] = "dummy"
    """``DummyVecEnv`` (measured faster on 2 cores: 201 vs 189 timesteps/s on Reach) or
    ``SubprocVecEnv``. Only ``dummy`` saves cleanly on Ctrl-C (subprocess envs die with it)."""
    goal_selection_strategy: Literal["future", "final", "episode"] = "future"
    """HER relabelling strategy (paper: "future")."""
    n_sampled_goal: int = 4
    """HER virtual goals per transition (paper: four)."""
    noise_sigma: float = 0.2
    """Ornstein-Uhlenbeck σ per action dimension (paper: OU noise, scale not given)."""
    noise_theta: float = 0.15
    """Ornstein-Uhlenbeck mean reversion θ (SB3's default)."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (SB3's default; the paper varies it per task). The resume file
    is the whole buffer (~0.3 GB on Reach at 1e6)."""
    learning_starts: int = 1_000
    """Random-action timesteps before learning; must cover one episode per env (HER)."""
    batch_size: int = 256
    """Minibatch size (SB3's default)."""
    tau: float = 0.005
    """Polyak coefficient of the target networks (SB3's default)."""
    gamma: float = 0.99
    """Discount factor (SB3's default)."""
    eval_every: int | None = None
    """Evaluate every this many timesteps. ``None``: per task (Reach 1000, others 20000)."""
    eval_episodes: int = 20
    """Deterministic episodes per evaluation."""
    eval_seed: int = 10_000
    """Env seed of the first evaluation episode (episode i uses ``eval_seed + i``)."""
    checkpoint_every: int | None = None
    """Save a model checkpoint (a medium-expert candidate) every this many timesteps; checkpoints
    between evaluations are evaluated only if chosen. ``None``: per task (Reach 500, others
    10000)."""
    resume_every: int | None = None
    """Save the replay buffer (the resume point) every this many timesteps; a multiple of
    ``checkpoint_every``. ``None``: per task (10 checkpoints)."""
    medium_window: tuple[float, float] = (0.6, 0.7)
    """Fractions of the expert's training time a medium-expert checkpoint should lie within."""
    medium_target: float = 0.65
    """Preferred fraction; the checkpoint nearest it is chosen."""
    medium_basis: Literal["wall_seconds", "timesteps"] = "wall_seconds"
    """What "training time" measures: wall seconds (the paper) or timesteps (reproducible)."""
    seed: int = 0
    """Seed of SB3 (torch, numpy, action space) and of the training envs."""
    torch_threads: int = 1
    """``torch.set_num_threads`` while training (restored afterwards)."""

    def __post_init__(self) -> None:
        def positive(name: str, value: int | None) -> None:
            if value is not None and value < 1:
                raise TrainingError(f"DDPGHERConfig.{name} must be ≥ 1, got {value}")

        for name in (
            "total_timesteps",
            "n_envs",
            "n_sampled_goal",
            "buffer_size",
            "batch_size",
            "eval_every",
            "eval_episodes",
            "checkpoint_every",
            "resume_every",
            "torch_threads",
        ):
            positive(name, getattr(self, name))
        if self.learning_starts < 0:
            raise TrainingError(f"DDPGHERConfig.learning_starts must be ≥ 0, got {self.learning_starts}")
        if not 0.0 <= self.target_success < 1.0:
            raise TrainingError(f"DDPGHERConfig.target_success must be in [0, 1), got {self.target_success}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise TrainingError(f"DDPGHERConfig.learning_rate must be > 0, got {self.learning_rate}")
        if not (math.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise TrainingError(f"DDPGHERConfig.noise_sigma must be ≥ 0, got {self.noise_sigma}")
        if not (math.isfinite(self.noise_theta) and self.noise_theta > 0):
            raise TrainingError(f"DDPGHERConfig.noise_theta must be > 0, got {self.noise_theta}")
        if not 0.0 < self.tau <= 1.0:
            raise TrainingError(f"DDPGHERConfig.tau must be in (0, 1], got {self.tau}")
        if not 0.0 <= self.gamma <= 1.0:
            raise TrainingError(f"DDPGHERConfig.gamma must be in [0, 1], got {self.gamma}")
        if self.vec_env not in ("dummy", "subproc"):
            raise TrainingError(f"DDPGHERConfig.vec_env must be 'dummy' or 'subproc', got {self.vec_env!r}")
        if self.goal_selection_strategy not in ("future", "final", "episode"):
            raise TrainingError(
                "DDPGHERConfig.goal_selection_strategy must be 'future', 'final' or 'episode', "
                f"got {self.goal_selection_strategy!r}"
            )
        if self.medium_basis not in ("wall_seconds", "timesteps"):
            raise TrainingError(
                f"DDPGHERConfig.medium_basis must be 'wall_seconds' or 'timesteps', got {self.medium_basis!r}"
            )
        lo, hi = self.medium_window
        if not 0.0 < lo <= hi < 1.0:
            raise TrainingError(
                f"DDPGHERConfig.medium_window must satisfy 0 < low ≤ high < 1, got {self.medium_window}"
            )
        if not lo <= self.medium_target <= hi:
            raise TrainingError(
                f"DDPGHERConfig.medium_target must lie in medium_window {self.medium_window}, got {self.medium_target}"
            )
        if (
            self.checkpoint_every is not None
            and self.resume_every is not None
            and self.resume_every % self.checkpoint_every
        ):
            raise TrainingError(
                f"DDPGHERConfig.resume_every ({self.resume_every}) must be a multiple of "
                f"checkpoint_every ({self.checkpoint_every})"
            )

    def resolve(self, task: str | FetchTask) -> DDPGHERConfig:
        """A copy with every ``None`` filled in from ``task``'s preset, validated against the task.

        Raises:
            TrainingError: ``learning_starts`` is shorter than one episode per env, or the
                filled-in cadences are inconsistent.
            DatasetError: ``task`` is not in the task table.
        """
        spec = task if isinstance(task, FetchTask) else resolve_task(task)
        preset = _PRESETS[spec.name]
        eval_every = self.eval_every if self.eval_every is not None else preset.eval_every
        checkpoint_every = self.checkpoint_every if self.checkpoint_every is not None else preset.checkpoint_every
        if self.resume_every is not None:
            resume_every = self.resume_every
        else:
            resume_every = max(checkpoint_every, preset.resume_every // checkpoint_every * checkpoint_every)
        resolved = dataclasses.replace(
            self,
            total_timesteps=self.total_timesteps if self.total_timesteps is not None else preset.total_timesteps,
            eval_every=eval_every,
            checkpoint_every=checkpoint_every,
            resume_every=resume_every,
        )
        need = self.n_envs * spec.max_episode_steps
        if resolved.learning_starts < need:
            raise TrainingError(
                f"DDPGHERConfig.learning_starts must be ≥ n_envs × max_episode_steps = {need} for HER "
                f"(it samples only finished episodes), got {resolved.learning_starts}"
            )
        return resolved

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form with a schema version (inverse of :meth:`from_dict`)."""
        data = dataclasses.asdict(self)
        data["medium_window"] = list(self.medium_window)
        data["schema"] = CONFIG_SCHEMA
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DDPGHERConfig:
        """Rebuild from :meth:`to_dict` output; unknown keys or another schema are rejected.

        Raises:
            TrainingError: unknown field or unsupported schema.
        """
        data = dict(data)
        schema = data.pop("schema", CONFIG_SCHEMA)
        if schema != CONFIG_SCHEMA:
            raise TrainingError(f"DDPGHERConfig schema {schema} is not supported (expected {CONFIG_SCHEMA})")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TrainingError(f"DDPGHERConfig has no field {unknown[0]!r}")
        if "medium_window" in data:
            lo, hi = data["medium_window"]
            data["medium_window"] = (float(lo), float(hi))
        return cls(**data)
