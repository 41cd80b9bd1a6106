"""Training settings of the ``ddpg-her`` family: :class:`DDPGHERConfig` and its per-task presets.

This module owns what a training run is configured with: the paper's DDPG + HER settings
(Section 4.2, "Training configuration") on top of SB3's defaults, their validation, the
per-task caps and cadences that fill ``None`` fields (:meth:`DDPGHERConfig.resolve`), and the
config's plain-JSON form stored in the manifest.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from autorl._validate import choice, from_dict, number, optional_number
from autorl.data._tasks import FetchTask, resolve_fetch_task
from autorl.errors import ConfigError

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
    """At the cap without reaching the target: ``True`` raises :class:`~autorl.errors.TrainingError` (state kept,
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
    train_reward: Literal["dense", "sparse"] = "dense"
    """The reward the agents learn from: the task's own (``dense``, the paper's setting) or the
    task's ``sparse`` twin (the env made with ``reward_type="sparse"``: −1 until the goal is within
    the success threshold, then 0), HER's own setting; Andrychowicz et al. (2017, Section 4.4)
    find DDPG+HER fails on Push with a shaped reward. Evaluation (success), checkpoints and the
    collected episodes are the task's either way: only the training reward changes."""
    action_noise: Literal["ou", "normal"] = "ou"
    """Exploration noise per action dimension with std :attr:`noise_sigma`: Ornstein-Uhlenbeck (the
    paper) or independent Gaussian (OpenAI's DDPG+HER, ``noise_eps``)."""
    random_eps: float = 0.0
    """Probability, per env and step after ``learning_starts``, of acting uniformly at random
    instead of policy + noise (OpenAI's DDPG+HER ``random_eps``: 0.3; the paper: 0)."""
    action_l2: float = 0.0
    """Weight λ of the actor's action penalty: the actor maximises Q(s, π(s)) − λ·mean(π(s)²)
    over the action dimensions (OpenAI's DDPG+HER ``action_l2``: 1.0; the paper: 0). It keeps
    the actor off the tanh bounds, where a Push gripper drives away from the block."""
    net_arch: tuple[int, ...] | None = None
    """Hidden layers of actor and critic (``None``: SB3's DDPG default, [400, 300])."""
    normalize_observations: bool = False
    """Normalise observations and goals by running mean and std, clipped to ±5 (SB3's
    ``VecNormalize(norm_reward=False, clip_obs=5)``; OpenAI's DDPG+HER normalises the same way).
    The statistics are saved next to every checkpoint (``ckpt_*.vecnormalize.pkl``) and applied
    when a checkpoint acts."""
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
        c = "DDPGHERConfig"
        for name in (
            "total_timesteps",
            "eval_every",
            "checkpoint_every",
            "resume_every",
        ):
            optional_number(c, name, getattr(self, name), integer=True, ge=1)
        for name in ("n_envs", "n_sampled_goal", "buffer_size", "batch_size", "eval_episodes", "torch_threads"):
            number(c, name, getattr(self, name), integer=True, ge=1)
        number(c, "learning_starts", self.learning_starts, integer=True, ge=0)
        number(c, "target_success", self.target_success, ge=0, lt=1)
        number(c, "learning_rate", self.learning_rate, gt=0)
        number(c, "noise_sigma", self.noise_sigma, ge=0)
        number(c, "noise_theta", self.noise_theta, gt=0)
        number(c, "tau", self.tau, gt=0, le=1)
        number(c, "gamma", self.gamma, ge=0, le=1)
        choice(c, "vec_env", self.vec_env, ("dummy", "subproc"))
        choice(c, "goal_selection_strategy", self.goal_selection_strategy, ("future", "final", "episode"))
        choice(c, "medium_basis", self.medium_basis, ("wall_seconds", "timesteps"))
        choice(c, "train_reward", self.train_reward, ("dense", "sparse"))
        choice(c, "action_noise", self.action_noise, ("ou", "normal"))
        number(c, "random_eps", self.random_eps, ge=0, le=1)
        number(c, "action_l2", self.action_l2, ge=0)
        if self.net_arch is not None:
            if isinstance(self.net_arch, list):
                object.__setattr__(self, "net_arch", tuple(self.net_arch))
            arch = self.net_arch
            if not (
                isinstance(arch, tuple)
                and arch
                and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in arch)
            ):
                raise ConfigError(c, "net_arch", "must be a non-empty list of layer widths ≥ 1, or null", arch)
        if not isinstance(self.normalize_observations, bool):
            raise ConfigError(c, "normalize_observations", "must be true or false", self.normalize_observations)
        number(c, "seed", self.seed, integer=True, ge=0)
        number(c, "eval_seed", self.eval_seed, integer=True, ge=0)
        window = self.medium_window
        if not (isinstance(window, tuple) and len(window) == 2 and all(isinstance(x, (int, float)) for x in window)):
            raise ConfigError(c, "medium_window", "must be a (low, high) pair of numbers", window)
        lo, hi = window
        if not 0.0 < lo <= hi < 1.0:
            raise ConfigError(c, "medium_window", "must satisfy 0 < low ≤ high < 1", window)
        number(c, "medium_target", self.medium_target, ge=lo, le=hi)
        if (
            self.checkpoint_every is not None
            and self.resume_every is not None
            and self.resume_every % self.checkpoint_every
        ):
            raise ConfigError(
                c,
                "resume_every",
                f"must be a multiple of checkpoint_every ({self.checkpoint_every})",
                self.resume_every,
            )

    def resolve(self, task: str | FetchTask) -> DDPGHERConfig:
        """A copy with every ``None`` filled in from ``task``'s preset, validated against the task.

        Raises:
            ConfigError: ``learning_starts`` is shorter than one episode per env, or the
                filled-in cadences are inconsistent.
            DatasetError: ``task`` is not in the task table.
        """
        spec = task if isinstance(task, FetchTask) else resolve_fetch_task(task)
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
            raise ConfigError(
                "DDPGHERConfig",
                "learning_starts",
                f"must be ≥ n_envs × max_episode_steps = {need} for HER (it samples only finished episodes)",
                resolved.learning_starts,
            )
        return resolved

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form with a schema version (inverse of :meth:`from_dict`)."""
        data = dataclasses.asdict(self)
        data["medium_window"] = list(self.medium_window)
        data["net_arch"] = None if self.net_arch is None else list(self.net_arch)
        data["schema"] = CONFIG_SCHEMA
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DDPGHERConfig:
        """Rebuild from :meth:`to_dict` output; unknown keys or another schema are rejected.

        Raises:
            ConfigError: unknown field or unsupported schema.
        """
        data = dict(data)
        if "medium_window" in data:
            lo, hi = data["medium_window"]
            data["medium_window"] = (float(lo), float(hi))
        if isinstance(data.get("net_arch"), list):
            data["net_arch"] = tuple(data["net_arch"])
        return from_dict(cls, data, schema=CONFIG_SCHEMA)
