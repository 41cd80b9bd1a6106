"""The ``ddpg-her`` behaviour family: SB3 DDPG + HER experts and medium-experts (Section 4.2).

This module owns training the two behaviour policies of the paper's Section 4.2, "Behavior
Policy Training", and wrapping them as picklable :class:`~autorl.data.BehaviourPolicy` objects:

* **expert**: DDPG (``MultiInputPolicy``) + HER trained "until convergence (success rate >
  90%)"; here: until an evaluation's success rate is strictly greater than
  :attr:`DDPGHERConfig.target_success`;
* **medium-expert**: "saved model of 60-70% of the expert training time"; here: the checkpoint
  whose cumulative training wall time, as a fraction of the expert's, lies in [0.6, 0.7] and is
  nearest 0.65 (:func:`select_medium_checkpoint`).

Paper settings, mapped onto Stable-Baselines3 (the paper used SB3 v2.3.2; we run the pinned
2.x): ``DDPG("MultiInputPolicy", ...)`` with library-default networks (actor and critic MLPs
of [400, 300]), learning rate 3e-4,
``HerReplayBuffer(goal_selection_strategy="future", n_sampled_goal=4)``, 4 vectorised envs
(``make_vec_env(..., n_envs=4)``) and Ornstein-Uhlenbeck action noise. The paper gives no OU
scale; we use σ = 0.2 (θ = 0.15, SB3's default), the setting of the DDPG paper (Lillicrap et
al., 2016), also the noise scale of OpenAI's DDPG+HER and of the RL Zoo's old DDPG+HER FetchReach
entry (``noise_std: 0.2``). SB3 adds the noise once per step with ``dt = 1e-2``, so within a
50-step episode it is a slow drift of std ≈ σ·√(t·dt) (≈ 0.14 at the last step). Every other
hyperparameter is SB3's default except one that must change: ``learning_starts`` (SB3: 100)
is 1000, the RL Zoo's value for HER on Fetch, because HER cannot sample before the first
episode ends (4 envs × 50 steps = 200 timesteps) and SB3 raises otherwise.

Definitions that the paper leaves open, made exact here:

* **success rate**: the fraction of :attr:`~DDPGHERConfig.eval_episodes` deterministic episodes
  whose *last* step reports ``info["is_success"]`` (SB3's ``EvalCallback`` rule), on the env
  seeds ``eval_seed, eval_seed + 1, ...`` -- the same goals at every evaluation.
* **training time**: cumulative wall seconds of training sessions (environment steps, gradient
  steps, evaluations, checkpoint writes); time lost after the last resume point of an
  interrupted session is not counted. Wall time on a shared machine is noisy: set
  ``medium_basis="timesteps"`` for a reproducible medium-expert.
* **timestep**: SB3's ``num_timesteps``, i.e. environment steps summed over the 4 envs. It
  advances by ``n_envs`` per vectorised step, so a cadence (``eval_every``, ...) fires at the
  first step at or past each multiple; pick multiples of ``n_envs`` to hit them exactly.

Training and evaluation envs come from :func:`autorl.data._envs.make_env` (the -v3 reset fix),
so the agents see the same dynamics as the rollout.

Measured here (2 shared cores, torch 1 thread, DummyVecEnv): FetchReachDense with the default
config reached 0.95 evaluated success after 9,000 timesteps and 62 s of training (67 s with
start-up); the medium-expert is the 6,500-timestep checkpoint (64% of the time). On 100 fresh
episodes the expert succeeds at the last step in 97% and the medium-expert in 24%.

Layout of ``out_dir`` (everything written atomically; the manifest last)::

    manifest.json                   config, checkpoints (timesteps, wall seconds, eval success),
                                    evaluations, sessions, resume point, expert, medium-expert
    checkpoints/ckpt_0000010000.zip SB3 ``model.save`` at each checkpoint (~4 MB: weights,
                                    target nets, optimiser states; all kept)
    resume/replay_buffer_*.pkl      SB3 ``save_replay_buffer`` at the resume point (one kept;
                                    deleted once the expert is found)

A rerun with the same ``out_dir`` resumes from the resume point (saved every
``resume_every`` timesteps, on Ctrl-C, and at the cap) or, once the expert exists, trains
nothing. Ctrl-C finishes the current step, evaluates and saves, then raises
``KeyboardInterrupt``; a second Ctrl-C aborts at once. A resumed run is not bit-identical to an
uninterrupted one (fresh env episodes and noise, re-seeded with ``seed + timesteps``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import signal
import threading
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from autorl._fs import atomic_path, atomic_write_text
from autorl.data._behaviour import ObsDict
from autorl.data._tasks import FetchTask, resolve_task
from autorl.errors import DatasetError, TrainingError

__all__ = [
    "MANIFEST_NAME",
    "CheckpointRecord",
    "DDPGHERConfig",
    "DDPGHERResult",
    "MediumChoice",
    "SB3Behaviour",
    "ddpg_her_behaviours",
    "evaluate_success",
    "select_medium_checkpoint",
    "train_ddpg_her",
]

logger = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
"""File name of the training manifest inside ``out_dir``."""
MANIFEST_SCHEMA = 1
CONFIG_SCHEMA = 1
_MANIFEST_KIND = "autorl.ddpg_her"

# Fields a rerun may change without invalidating the run in out_dir: raising the cap continues
# training; the rest only change when state is written or whether the cap is an error.
_RESUMABLE_FIELDS = frozenset({"total_timesteps", "require_target", "resume_every"})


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
    config. Defaults are the paper's settings and SB3's defaults (see the module docstring for
    the one change, ``learning_starts``).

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


@dataclass(frozen=True, kw_only=True)
class DDPGHERResult:
    """What :func:`train_ddpg_her` produced (also recorded in ``out_dir/manifest.json``)."""

    task: str
    """Short task name."""
    out_dir: Path
    """The training directory."""
    reached_target: bool
    """Whether the expert's evaluated success exceeded ``target_success``."""
    expert_checkpoint: Path
    """SB3 zip of the expert."""
    expert_timesteps: int
    """Timesteps trained when the expert was saved."""
    expert_seconds: float
    """Cumulative training wall seconds when the expert was saved."""
    expert_success: float
    """Evaluated success rate of the expert."""
    medium_checkpoint: Path
    """SB3 zip of the medium-expert."""
    medium_timesteps: int
    """Timesteps trained when the medium-expert was saved."""
    medium_seconds: float
    """Cumulative training wall seconds when the medium-expert was saved."""
    medium_success: float
    """Evaluated success rate of the medium-expert."""
    medium_fraction: float
    """Medium-expert training time / expert training time (on ``medium_basis``)."""
    medium_in_window: bool
    """Whether ``medium_fraction`` lies in ``medium_window``."""
    trained_timesteps: int
    """Timesteps trained in total (equal to ``expert_timesteps`` when the target was reached)."""
    trained_seconds: float
    """Cumulative training wall seconds in total."""

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        for key in ("out_dir", "expert_checkpoint", "medium_checkpoint"):
            data[key] = str(data[key])
        return data


# ---------------------------------------------------------------------------------------------
# Environments and evaluation


def _make_train_env(env_id: str) -> Any:
    """Factory for ``make_vec_env``: a module-level function so subprocess envs can pickle it."""
    from autorl.data._envs import make_env

    return make_env(env_id)


def _make_vec_env(task: FetchTask, config: DDPGHERConfig, seed: int) -> Any:
    import functools

    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    return make_vec_env(
        functools.partial(_make_train_env, task.env_id),
        n_envs=config.n_envs,
        seed=seed,
        vec_env_cls=DummyVecEnv if config.vec_env == "dummy" else SubprocVecEnv,
    )


def _predict_batch(model: Any, obs: list[ObsDict]) -> npt.NDArray[np.float32]:
    batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    action, _ = model.predict(batch, deterministic=True)
    return np.asarray(action, dtype=np.float32)


def evaluate_success(
    model: Any,
    task: str | FetchTask,
    *,
    n_episodes: int,
    seed: int,
    envs: list[Any] | None = None,
) -> float:
    """Success rate of ``model`` over ``n_episodes`` deterministic episodes (Section 4.2, "> 90%").

    Episode ``i`` resets its env with seed ``seed + i``; an episode succeeds when its last step
    (the step limit; Fetch envs never terminate) reports ``info["is_success"]``. The episodes run
    in lockstep with one batched ``model.predict`` per step.

    Args:
        model: anything with SB3's ``predict(obs_dict_batch, deterministic=True)``.
        task: short name, Gymnasium id or :class:`FetchTask`.
        n_episodes: number of episodes (≥ 1).
        seed: env seed of the first episode.
        envs: ``n_episodes`` envs to reuse (created with :func:`autorl.data._envs.make_env`
            when ``None``).

    Example:
        >>> from stable_baselines3 import DDPG  # doctest: +SKIP
        >>> evaluate_success(DDPG.load("ckpt.zip"), "FetchReachDense", n_episodes=10, seed=0)  # doctest: +SKIP
        0.9
    """
    from autorl.data._envs import make_env

    spec = task if isinstance(task, FetchTask) else resolve_task(task)
    if n_episodes < 1:
        raise TrainingError(f"n_episodes must be ≥ 1, got {n_episodes}")
    if envs is None:
        envs = [make_env(spec) for _ in range(n_episodes)]
    if len(envs) != n_episodes:
        raise TrainingError(f"evaluate_success got {len(envs)} envs for {n_episodes} episodes")
    obs: list[ObsDict] = [env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]
    active = list(range(n_episodes))
    success = np.zeros(n_episodes, dtype=bool)
    while active:
        actions = _predict_batch(model, [obs[i] for i in active])
        still = []
        for i, action in zip(active, actions, strict=True):
            obs[i], _r, terminated, truncated, info = envs[i].step(action)
            if terminated or truncated:
                success[i] = bool(info.get("is_success", 0.0))
            else:
                still.append(i)
        active = still
    return float(success.mean())


# ---------------------------------------------------------------------------------------------
# Manifest and files


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("autorl", "stable_baselines3", "torch", "gymnasium", "gymnasium_robotics", "mujoco"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:  # pragma: no cover - every dependency is installed
            out[pkg] = "unknown"
    return out


def _read_manifest(out_dir: Path) -> dict[str, Any] | None:
    path = out_dir / MANIFEST_NAME
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TrainingError(f"{path}: not a readable ddpg-her manifest ({exc})") from exc
    if not isinstance(data, dict) or data.get("kind") != _MANIFEST_KIND:
        raise TrainingError(
            f"{path}: not a ddpg-her manifest (kind {data.get('kind') if isinstance(data, dict) else None!r})"
        )
    if data.get("schema") != MANIFEST_SCHEMA:
        raise TrainingError(
            f"{path}: manifest schema {data.get('schema')} is not supported (expected {MANIFEST_SCHEMA})"
        )
    return data


def _write_manifest(out_dir: Path, manifest: Mapping[str, Any]) -> None:
    atomic_write_text(out_dir / MANIFEST_NAME, json.dumps(manifest, indent=2, allow_nan=False) + "\n")


def _save_model(model: Any, target: Path) -> None:
    with atomic_path(target) as tmp, open(tmp, "wb") as fh:
        model.save(fh)


def _save_replay_buffer(model: Any, target: Path) -> None:
    with atomic_path(target) as tmp, open(tmp, "wb") as fh:
        model.save_replay_buffer(fh)


def _check_compatible(manifest: Mapping[str, Any], task: FetchTask, config: DDPGHERConfig, out_dir: Path) -> None:
    path = out_dir / MANIFEST_NAME
    if manifest.get("task") != task.name:
        raise TrainingError(
            f"{path}: trained for task {manifest.get('task')!r}, not {task.name!r}; use another out_dir"
        )
    stored = DDPGHERConfig.from_dict(manifest["config"]).to_dict()
    wanted = config.to_dict()
    for key in sorted(wanted):
        if key not in _RESUMABLE_FIELDS and stored.get(key) != wanted[key]:
            raise TrainingError(
                f"{path}: config field {key} is {stored.get(key)!r} there, {wanted[key]!r} now; "
                "use another out_dir or the same config"
            )


@contextlib.contextmanager
def _sigint_flag() -> Iterator[threading.Event]:
    """Turn the first Ctrl-C into a flag (finish the step, save, stop); a second one aborts."""
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum: int, frame: Any) -> None:
        if flag.is_set():
            raise KeyboardInterrupt
        flag.set()
        logger.warning("Ctrl-C: saving a checkpoint and the replay buffer; press again to abort now")

    signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


# ---------------------------------------------------------------------------------------------
# Training


def _crossed(t: int, step: int, every: int) -> bool:
    """Whether going from ``t - step`` to ``t`` timesteps passed a multiple of ``every``."""
    return t // every != (t - step) // every


class _Trainer:
    """Bookkeeping of one training session: evaluations, checkpoints, resume points, manifest."""

    def __init__(
        self,
        *,
        task: FetchTask,
        config: DDPGHERConfig,
        out_dir: Path,
        manifest: dict[str, Any],
        base_seconds: float,
        start_timesteps: int,
        interrupted: threading.Event,
    ) -> None:
        from autorl.data._envs import make_env

        if config.eval_every is None or config.checkpoint_every is None or config.resume_every is None:
            raise TrainingError("DDPGHERConfig must be resolved for a task before training")  # pragma: no cover
        self.task = task
        self.config = config
        self.eval_every = config.eval_every
        self.checkpoint_every = config.checkpoint_every
        self.resume_every = config.resume_every
        self.out_dir = out_dir
        self.manifest = manifest
        self.base_seconds = base_seconds
        self.timesteps = start_timesteps
        self.interrupted = interrupted
        self.started = time.perf_counter()
        self.eval_envs = [make_env(task) for _ in range(config.eval_episodes)]
        self.expert: CheckpointRecord | None = None

    def seconds(self) -> float:
        """Cumulative training wall seconds (earlier sessions up to the resume point + this one)."""
        return self.base_seconds + (time.perf_counter() - self.started)

    def evaluate(self, model: Any) -> float:
        t = int(model.num_timesteps)
        evals = self.manifest["evaluations"]
        if evals and evals[-1]["timesteps"] == t:  # already evaluated this very model
            return float(evals[-1]["success"])
        success = evaluate_success(
            model, self.task, n_episodes=self.config.eval_episodes, seed=self.config.eval_seed, envs=self.eval_envs
        )
        evals.append({"timesteps": t, "wall_seconds": round(self.seconds(), 3), "success": success})
        return success

    def checkpoint(
        self, model: Any, success: float | None, kind: Literal["periodic", "expert", "interrupt", "final"]
    ) -> CheckpointRecord:
        t = int(model.num_timesteps)
        rel = f"checkpoints/ckpt_{t:010d}.zip"
        _save_model(model, self.out_dir / rel)
        record = CheckpointRecord(
            file=rel, timesteps=t, wall_seconds=round(self.seconds(), 3), eval_success=success, kind=kind
        )
        ckpts = [c for c in self.manifest["checkpoints"] if c["timesteps"] != t]
        self.manifest["checkpoints"] = [*ckpts, record.to_dict()]
        return record

    def save_resume_point(self, model: Any, record: CheckpointRecord) -> None:
        """Replay buffer + manifest pointing at ``record``; then drop the previous buffer."""
        old = self.manifest.get("resume")
        rel = f"resume/replay_buffer_{record.timesteps:010d}.pkl"
        _save_replay_buffer(model, self.out_dir / rel)
        self.manifest["resume"] = {
            "checkpoint": record.file,
            "replay_buffer": rel,
            "timesteps": record.timesteps,
            "wall_seconds": record.wall_seconds,
        }
        self.write()
        if old and old.get("replay_buffer") != rel:
            with contextlib.suppress(FileNotFoundError):
                (self.out_dir / old["replay_buffer"]).unlink()

    def drop_resume_point(self) -> None:
        """The expert exists: the replay buffer (hundreds of MB) is no longer needed."""
        old = self.manifest.get("resume")
        self.manifest["resume"] = None
        self.write()
        if old:
            with contextlib.suppress(FileNotFoundError):
                (self.out_dir / old["replay_buffer"]).unlink()

    def write(self) -> None:
        session = self.manifest["sessions"][-1]
        session["seconds"] = round(time.perf_counter() - self.started, 3)
        session["end_timesteps"] = self.timesteps
        _write_manifest(self.out_dir, self.manifest)

    def on_step(self, model: Any, bar: Any) -> bool:
        """Called after every vectorised step; ``False`` stops ``model.learn``."""
        t = self.timesteps = int(model.num_timesteps)
        step = self.config.n_envs
        bar.update(t - bar.n)
        if self.interrupted.is_set():
            return False
        success: float | None = None
        if _crossed(t, step, self.eval_every):
            success = self.evaluate(model)
            bar.set_postfix(success=f"{success:.2f}", refresh=False)
            if success > self.config.target_success:
                self.expert = self.checkpoint(model, success, "expert")
                self.write()
                return False
        if _crossed(t, step, self.checkpoint_every):
            record = self.checkpoint(model, success, "periodic")
            if _crossed(t, step, self.resume_every):  # resume_every is a multiple of checkpoint_every
                self.save_resume_point(model, record)
                return True
            self.write()
        elif success is not None:
            self.write()
        return True


def _make_callback(trainer: _Trainer, bar: Any) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class _Callback(BaseCallback):  # type: ignore[misc]
        def _on_step(self) -> bool:
            return trainer.on_step(self.model, bar)

    return _Callback()


def _new_manifest(task: FetchTask, config: DDPGHERConfig) -> dict[str, Any]:
    return {
        "kind": _MANIFEST_KIND,
        "schema": MANIFEST_SCHEMA,
        "task": task.name,
        "env_id": task.env_id,
        "config": config.to_dict(),
        "versions": _versions(),
        "created": _now(),
        "status": "training",
        "checkpoints": [],
        "evaluations": [],
        "sessions": [],
        "resume": None,
        "expert": None,
        "medium": None,
    }


def _build_model(task: FetchTask, config: DDPGHERConfig, env: Any) -> Any:
    from stable_baselines3 import DDPG, HerReplayBuffer

    return DDPG(
        "MultiInputPolicy",
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=config.tau,
        gamma=config.gamma,
        action_noise=_make_noise(task, config),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={
            "goal_selection_strategy": config.goal_selection_strategy,
            "n_sampled_goal": config.n_sampled_goal,
        },
        seed=config.seed,
        device="cpu",
        verbose=0,
    )


def _make_noise(task: FetchTask, config: DDPGHERConfig) -> Any:
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise, VectorizedActionNoise

    n = task.action_size
    return VectorizedActionNoise(
        OrnsteinUhlenbeckActionNoise(mean=np.zeros(n), sigma=config.noise_sigma * np.ones(n), theta=config.noise_theta),
        n_envs=config.n_envs,
    )


def _resume_model(task: FetchTask, config: DDPGHERConfig, out_dir: Path, resume: Mapping[str, Any], env: Any) -> Any:
    from stable_baselines3 import DDPG

    ckpt = out_dir / resume["checkpoint"]
    buffer = out_dir / resume["replay_buffer"]
    for path in (ckpt, buffer):
        if not path.exists():
            raise TrainingError(f"{path}: resume file listed in {out_dir / MANIFEST_NAME} is missing")
    model = DDPG.load(ckpt, env=env, device="cpu")
    with warnings.catch_warnings():
        # SB3 warns that the last episode is truncated: intended, the envs restart anyway
        warnings.filterwarnings("ignore", message="The last trajectory in the replay buffer will be truncated")
        model.load_replay_buffer(buffer)
    model.action_noise = _make_noise(task, config)  # fresh OU state; episodes restart too
    model.set_random_seed(config.seed + int(model.num_timesteps))
    return model


def _finish(
    task: FetchTask,
    config: DDPGHERConfig,
    out_dir: Path,
    manifest: dict[str, Any],
    expert: CheckpointRecord,
    envs: list[Any] | None = None,
) -> DDPGHERResult:
    """Choose the medium-expert (evaluating it if it fell between evaluations), record both."""
    checkpoints = [CheckpointRecord.from_dict(c) for c in manifest["checkpoints"]]
    choice = select_medium_checkpoint(
        checkpoints, expert, window=config.medium_window, target=config.medium_target, basis=config.medium_basis
    )
    if not choice.in_window:
        lo, hi = config.medium_window
        warnings.warn(
            f"{task.name}: no checkpoint at {lo:.0%}–{hi:.0%} of the expert's training time; "
            f"medium-expert is {choice.checkpoint.file} at {choice.fraction:.0%} "
            "(lower checkpoint_every for a closer one)",
            RuntimeWarning,
            stacklevel=3,
        )
    medium = choice.checkpoint
    if medium.eval_success is None:
        success = evaluate_success(
            _load_policy_model(out_dir / medium.file),
            task,
            n_episodes=config.eval_episodes,
            seed=config.eval_seed,
            envs=envs,
        )
        medium = dataclasses.replace(medium, eval_success=success)
        manifest["checkpoints"] = [
            medium.to_dict() if c["timesteps"] == medium.timesteps else c for c in manifest["checkpoints"]
        ]
    manifest["expert"] = expert.to_dict()
    manifest["medium"] = {**medium.to_dict(), "fraction": choice.fraction, "in_window": choice.in_window}
    return _result_from_manifest(task, out_dir, manifest)


def _result_from_manifest(task: FetchTask, out_dir: Path, manifest: Mapping[str, Any]) -> DDPGHERResult:
    expert, medium = manifest["expert"], manifest["medium"]
    for rec in (expert, medium):
        if not (out_dir / rec["file"]).exists():
            raise TrainingError(f"{out_dir / rec['file']}: checkpoint listed in {out_dir / MANIFEST_NAME} is missing")
    last = manifest["checkpoints"][-1]
    return DDPGHERResult(
        task=task.name,
        out_dir=out_dir,
        reached_target=manifest["status"] == "expert",
        expert_checkpoint=out_dir / expert["file"],
        expert_timesteps=int(expert["timesteps"]),
        expert_seconds=float(expert["wall_seconds"]),
        expert_success=float(expert["eval_success"]),
        medium_checkpoint=out_dir / medium["file"],
        medium_timesteps=int(medium["timesteps"]),
        medium_seconds=float(medium["wall_seconds"]),
        medium_success=float(medium["eval_success"]),
        medium_fraction=float(medium["fraction"]),
        medium_in_window=bool(medium["in_window"]),
        trained_timesteps=int(last["timesteps"]),
        trained_seconds=float(last["wall_seconds"]),
    )


def _cap_outcome(
    task: FetchTask, config: DDPGHERConfig, out_dir: Path, manifest: dict[str, Any], envs: list[Any] | None = None
) -> DDPGHERResult:
    """The cap was reached without the target: raise, or take the last checkpoint (flagged)."""
    assert config.total_timesteps is not None
    checkpoints = [CheckpointRecord.from_dict(c) for c in manifest["checkpoints"]]
    best_success = max((float(e["success"]) for e in manifest["evaluations"]), default=0.0)
    if config.require_target:
        raise TrainingError(
            f"{task.name}: best evaluated success {best_success:.2f} after {config.total_timesteps} timesteps "
            f"(total_timesteps cap) did not exceed target_success={config.target_success}; "
            f"raise total_timesteps and rerun to resume from {out_dir}"
        )
    last = max(checkpoints, key=lambda c: c.timesteps)
    warnings.warn(
        f"{task.name}: target_success={config.target_success} not reached within {config.total_timesteps} "
        f"timesteps (best {best_success:.2f}); using the last checkpoint {last.file} "
        f"(success {last.eval_success}) as the expert",
        RuntimeWarning,
        stacklevel=3,
    )
    result = _finish(task, config, out_dir, manifest, last, envs)
    _write_manifest(out_dir, manifest)
    return result


def train_ddpg_her(
    task: str | FetchTask,
    config: DDPGHERConfig | None = None,
    *,
    out_dir: str | Path,
    progress: bool = True,
    resume: bool = True,
) -> DDPGHERResult:
    """Train the expert and pick the medium-expert for ``task`` (Section 4.2, "Behavior Policy Training").

    Trains SB3 DDPG + HER (see the module docstring for the exact settings), evaluating every
    ``eval_every`` timesteps and checkpointing every ``checkpoint_every``, until an evaluation's
    success rate exceeds ``target_success`` (that model, saved at once, is the expert) or the
    ``total_timesteps`` cap is reached. Then :func:`select_medium_checkpoint` picks the
    medium-expert. Everything is recorded in ``out_dir/manifest.json``.

    Args:
        task: short name, Gymnasium id or :class:`FetchTask`.
        config: training settings (default :class:`DDPGHERConfig`); ``None`` fields are filled
            per task (:meth:`DDPGHERConfig.resolve`).
        out_dir: training directory; reused and resumed when it holds a run of the same task
            and config (only ``total_timesteps``, ``require_target`` and ``resume_every`` may
            differ).
        progress: show a tqdm bar of timesteps with the latest evaluated success.
        resume: continue the run found in ``out_dir``; ``False`` refuses a non-empty run
            directory instead of overwriting it.

    Returns:
        Paths, timesteps, seconds and success rates of the expert and the medium-expert.

    Raises:
        TrainingError: bad config, a run of another task/config in ``out_dir``, missing or
            corrupt files, or the cap reached without the target while ``require_target``.
        KeyboardInterrupt: after Ctrl-C, once the state is saved (rerun to continue).

    Example:
        >>> res = train_ddpg_her("FetchReachDense", DDPGHERConfig(seed=0), out_dir="agents/reach")  # doctest: +SKIP
        >>> res.expert_success > 0.9, res.medium_in_window  # doctest: +SKIP
        (True, True)
    """
    import torch
    from tqdm.auto import tqdm

    spec = task if isinstance(task, FetchTask) else resolve_task(task)
    cfg = (config or DDPGHERConfig()).resolve(spec)
    assert cfg.total_timesteps is not None
    out = Path(out_dir)
    manifest = _read_manifest(out)
    if manifest is not None and not resume:
        raise TrainingError(f"{out / MANIFEST_NAME}: a ddpg-her run exists; pass resume=True or use an empty out_dir")
    if manifest is not None:
        _check_compatible(manifest, spec, cfg, out)
        manifest["config"] = cfg.to_dict()
        if manifest["status"] == "expert":
            return _result_from_manifest(spec, out, manifest)
        res = manifest.get("resume")
        if res is not None and res["timesteps"] >= cfg.total_timesteps:
            return _cap_outcome(spec, cfg, out, manifest)
    else:
        manifest = _new_manifest(spec, cfg)
    out.mkdir(parents=True, exist_ok=True)

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    env = None
    bar = None
    try:
        res = manifest.get("resume")
        base_seconds = 0.0
        if res is not None:
            # drop what was saved after the resume point; it is about to be redone
            keep = [c for c in manifest["checkpoints"] if c["timesteps"] <= res["timesteps"]]
            for c in manifest["checkpoints"]:
                if c["timesteps"] > res["timesteps"]:
                    with contextlib.suppress(FileNotFoundError):
                        (out / c["file"]).unlink()
            manifest["checkpoints"] = keep
            manifest["evaluations"] = [e for e in manifest["evaluations"] if e["timesteps"] <= res["timesteps"]]
            base_seconds = float(res["wall_seconds"])
            env = _make_vec_env(spec, cfg, cfg.seed + int(res["timesteps"]))
            model = _resume_model(spec, cfg, out, res, env)
        else:
            manifest["checkpoints"], manifest["evaluations"] = [], []
            env = _make_vec_env(spec, cfg, cfg.seed)
            model = _build_model(spec, cfg, env)
        start = int(model.num_timesteps)
        manifest["status"] = "training"
        manifest["sessions"].append(
            {"started": _now(), "start_timesteps": start, "end_timesteps": start, "seconds": 0.0}
        )
        bar = tqdm(
            total=cfg.total_timesteps,
            initial=start,
            desc=f"ddpg-her {spec.name}",
            unit="step",
            disable=not progress,
            dynamic_ncols=True,
        )
        with _sigint_flag() as interrupted:
            trainer = _Trainer(
                task=spec,
                config=cfg,
                out_dir=out,
                manifest=manifest,
                base_seconds=base_seconds,
                start_timesteps=start,
                interrupted=interrupted,
            )
            trainer.write()
            if start < cfg.total_timesteps:
                model.learn(
                    total_timesteps=cfg.total_timesteps - start,
                    callback=_make_callback(trainer, bar),
                    reset_num_timesteps=res is None,
                    log_interval=None,
                    progress_bar=False,
                )
            trainer.timesteps = int(model.num_timesteps)
            bar.update(trainer.timesteps - bar.n)
            if trainer.expert is None:
                # interrupted or capped: evaluate and save the final state as a resume point
                success = trainer.evaluate(model)
                bar.set_postfix(success=f"{success:.2f}", refresh=True)
                if success > cfg.target_success:
                    trainer.expert = trainer.checkpoint(model, success, "expert")
                else:
                    record = trainer.checkpoint(model, success, "interrupt" if interrupted.is_set() else "final")
                    manifest["status"] = "interrupted" if interrupted.is_set() else "cap_reached"
                    trainer.save_resume_point(model, record)
                    if interrupted.is_set():
                        logger.warning(
                            "interrupted at %d timesteps; state saved in %s, rerun to resume", record.timesteps, out
                        )
                        raise KeyboardInterrupt
                    return _cap_outcome(spec, cfg, out, manifest, trainer.eval_envs)
            manifest["status"] = "expert"
            result = _finish(spec, cfg, out, manifest, trainer.expert, trainer.eval_envs)
            trainer.drop_resume_point()
            return result
    finally:
        if bar is not None:
            bar.close()
        if env is not None:
            env.close()
        torch.set_num_threads(prev_threads)


# ---------------------------------------------------------------------------------------------
# Behaviour policies


# Models loaded in this process, by (checkpoint path, mtime): rollout workers unpickle the
# behaviours once per chunk of episodes, and should load each model only once.
_MODEL_CACHE: dict[tuple[str, int], Any] = {}


def _load_policy_model(path: Path) -> Any:
    from stable_baselines3 import DDPG
    from stable_baselines3.common.buffers import DictReplayBuffer

    if not path.is_file():
        raise DatasetError(f"{path}: ddpg-her checkpoint not found")
    key = (str(path.resolve()), path.stat().st_mtime_ns)
    model = _MODEL_CACHE.get(key)
    if model is None:
        try:
            # acting needs no replay buffer: a 1-slot plain one avoids HER's "needs an env" check
            model = DDPG.load(
                path,
                device="cpu",
                custom_objects={"replay_buffer_class": DictReplayBuffer, "replay_buffer_kwargs": {}, "buffer_size": 1},
            )
        except Exception as exc:  # SB3 raises assorted errors for a bad zip
            raise DatasetError(f"{path}: not a loadable SB3 DDPG checkpoint ({type(exc).__name__}: {exc})") from exc
        _MODEL_CACHE[key] = model
    return model


class SB3Behaviour:
    """A trained SB3 policy as a :class:`~autorl.data.BehaviourPolicy` (Section 4.2).

    Picklable: only the checkpoint path and the name travel to rollout workers; the model is
    loaded lazily on the first :meth:`act` in each process (and cached per process). Acting is
    ``model.predict(obs, deterministic=True)``; ``rng`` is unused, so the policy is a pure
    function of the observation.

    Example:
        >>> expert = SB3Behaviour(name="expert", checkpoint="agents/reach/checkpoints/ckpt_0000008000.zip")
        >>> import pickle; pickle.loads(pickle.dumps(expert)).name
        'expert'
    """

    name: str
    """``expert`` or ``medium-expert``."""

    def __init__(self, *, name: str, checkpoint: str | Path, torch_threads: int | None = 1) -> None:
        """
        Args:
            name: label stored per episode.
            checkpoint: SB3 zip written by :func:`train_ddpg_her`.
            torch_threads: ``torch.set_num_threads`` applied when the model is first loaded in a
                process (``None``: leave it).
        """
        self.name = name
        self.checkpoint = Path(checkpoint)
        self.torch_threads = torch_threads
        self._model: Any = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_model"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def __repr__(self) -> str:
        return f"SB3Behaviour(name={self.name!r}, checkpoint={str(self.checkpoint)!r})"

    def _get_model(self) -> Any:
        if self._model is None:
            if self.torch_threads is not None:
                import torch

                torch.set_num_threads(self.torch_threads)
            self._model = _load_policy_model(self.checkpoint)
        return self._model

    def act(self, obs: ObsDict, rng: np.random.Generator) -> npt.NDArray[np.float32]:
        """Deterministic action in [-1, 1]^4 for one dict observation (``rng`` is unused).

        Raises:
            DatasetError: the checkpoint is missing or not loadable.
        """
        action, _ = self._get_model().predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float32).reshape(-1)


def ddpg_her_behaviours(
    task: str | FetchTask,
    config: DDPGHERConfig | None = None,
    *,
    out_dir: str | Path,
    progress: bool = True,
) -> tuple[SB3Behaviour, SB3Behaviour]:
    """(expert, medium-expert) for the rollout, training them first unless ``out_dir`` has them.

    Args:
        task: short name, Gymnasium id or :class:`FetchTask`.
        config: training settings (default :class:`DDPGHERConfig`).
        out_dir: training directory (resumed / reused, see :func:`train_ddpg_her`).
        progress: show the training progress bar.

    Raises:
        TrainingError: as :func:`train_ddpg_her`.

    Example:
        >>> expert, medium = ddpg_her_behaviours("FetchReachDense", out_dir="agents/reach")  # doctest: +SKIP
        >>> expert.name, medium.name  # doctest: +SKIP
        ('expert', 'medium-expert')
    """
    result = train_ddpg_her(task, config, out_dir=out_dir, progress=progress, resume=True)
    threads = (config or DDPGHERConfig()).torch_threads
    return (
        SB3Behaviour(name="expert", checkpoint=result.expert_checkpoint, torch_threads=threads),
        SB3Behaviour(name="medium-expert", checkpoint=result.medium_checkpoint, torch_threads=threads),
    )
