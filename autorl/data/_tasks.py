"""Tasks: the Fetch task table, and any other Gymnasium id with a Box action space.

The flat state that every later stage sees is ``concat(observation, achieved_goal,
desired_goal)`` for Fetch (Section 4.2, "Dataset collection Process"); :class:`ObservationLayout`
holds the slices of each part so that distillation can read goals back out of a flat state.

Any other registered Gymnasium id (``Hopper-v5``, ``InvertedPendulum-v5``, a goal-conditioned
``PointMaze``…) resolves to a :class:`GymTask`, read from the env's own spaces once per process:

* the action space must be a bounded ``Box`` (PLAS decodes actions through a tanh); actions
  are [-1, 1] everywhere in autorl, and :func:`~autorl.data.make_env` rescales them to the
  env's bounds with Gymnasium's ``RescaleAction`` where those differ;
* a ``Box`` observation is flattened as is; a ``Dict`` of boxes is concatenated in a recorded
  order (``observation, achieved_goal, desired_goal`` first when present), so goal-conditioned
  tasks keep their goal slices and Algorithm 1's success term; without goals it is off;
* episodes end as the env says: ``terminated`` → ``terminal``, ``truncated`` → ``timeout``
  (Fetch's success-ends-the-episode rule is only for the Fetch table).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from autorl.errors import DatasetError

__all__ = [
    "TASKS",
    "FetchTask",
    "GymTask",
    "ObservationLayout",
    "Task",
    "fetch_task",
    "register_fetch_envs",
    "resolve_fetch_task",
    "resolve_task",
    "task_names",
]


@dataclass(frozen=True, kw_only=True)
class ObservationLayout:
    """Where each part of a Fetch dict observation lies in the flat state vector."""

    observation: tuple[int, int]
    """[start, stop) of the robot/object ``observation`` part."""
    achieved_goal: tuple[int, int]
    """[start, stop) of ``achieved_goal`` (gripper or object position)."""
    desired_goal: tuple[int, int]
    """[start, stop) of ``desired_goal`` (target position)."""

    @property
    def size(self) -> int:
        """Width of the flat state."""
        return self.desired_goal[1]

    def to_dict(self) -> dict[str, list[int]]:
        return {
            "observation": list(self.observation),
            "achieved_goal": list(self.achieved_goal),
            "desired_goal": list(self.desired_goal),
        }

    @classmethod
    def from_dict(cls, data: dict[str, list[int]]) -> ObservationLayout:
        return cls(
            observation=(int(data["observation"][0]), int(data["observation"][1])),
            achieved_goal=(int(data["achieved_goal"][0]), int(data["achieved_goal"][1])),
            desired_goal=(int(data["desired_goal"][0]), int(data["desired_goal"][1])),
        )


def _layout(obs_dim: int, goal_dim: int = 3) -> ObservationLayout:
    return ObservationLayout(
        observation=(0, obs_dim),
        achieved_goal=(obs_dim, obs_dim + goal_dim),
        desired_goal=(obs_dim + goal_dim, obs_dim + 2 * goal_dim),
    )


@dataclass(frozen=True, kw_only=True)
class FetchTask:
    """One row of the task table."""

    name: str
    """Short name, e.g. ``FetchReachDense``."""
    env_id: str
    """Gymnasium id registered by the pinned gymnasium-robotics (``-v3``)."""
    layout: ObservationLayout
    """Slices of the flat state."""
    action_size: int
    """Width of the action vector (dx, dy, dz, gripper)."""
    max_episode_steps: int
    """Step limit of the TimeLimit wrapper; episodes that reach it end with ``timeout``."""
    success_threshold: float
    """Distance under which ``info["is_success"]`` is 1 (the env's ``distance_threshold``)."""

    @property
    def state_size(self) -> int:
        """Width of the flat state."""
        return self.layout.size

    @property
    def goal_layout(self) -> ObservationLayout:
        """The goal slices (Fetch tasks always have them)."""
        return self.layout

    @property
    def episode_rule(self) -> Literal["success", "env"]:
        """``success``: success (after 2 steps) ends an episode as ``terminal`` (Section 4.2)."""
        return "success"

    def layout_dict(self) -> dict[str, list[int]]:
        """The flat-state layout a dataset of this task records."""
        return self.layout.to_dict()

    @property
    def family(self) -> str:
        return "fetch"


@dataclass(frozen=True, kw_only=True)
class GymTask:
    """Any other Gymnasium task with a bounded Box action space, read from the env's spaces."""

    name: str
    """The Gymnasium id itself (``Hopper-v5``)."""
    env_id: str
    parts: tuple[tuple[str, int, int], ...]
    """Flat-state layout: (dict key or ``observation``, start, stop), in concatenation order."""
    dict_observation: bool
    """The env returns a ``Dict`` observation (flattened in :attr:`parts` order)."""
    action_size: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    """The env's own action bounds (autorl acts in [-1, 1] and rescales)."""
    max_episode_steps: int
    """The env's TimeLimit (``truncated`` then ends the episode)."""
    success_threshold: float = 0.05
    """Goal distance for Algorithm 1's success term (goal-conditioned tasks only)."""

    @property
    def state_size(self) -> int:
        return self.parts[-1][2]

    @property
    def goal_layout(self) -> ObservationLayout | None:
        """The goal slices when the observation has ``achieved_goal`` and ``desired_goal``."""
        d = {k: (a, b) for k, a, b in self.parts}
        if {"observation", "achieved_goal", "desired_goal"} <= set(d):
            return ObservationLayout(
                observation=d["observation"], achieved_goal=d["achieved_goal"], desired_goal=d["desired_goal"]
            )
        return None

    @property
    def episode_rule(self) -> Literal["success", "env"]:
        return "env"

    @property
    def needs_rescale(self) -> bool:
        return any(lo != -1.0 for lo in self.action_low) or any(hi != 1.0 for hi in self.action_high)

    def layout_dict(self) -> dict[str, list[int]]:
        return {k: [a, b] for k, a, b in self.parts}

    @property
    def family(self) -> str:
        return "gymnasium"


Task = FetchTask | GymTask
"""What :func:`resolve_task` returns."""


TASKS: dict[str, FetchTask] = {
    t.name: t
    for t in (
        FetchTask(
            name="FetchReachDense",
            env_id="FetchReachDense-v3",
            layout=_layout(10),
            action_size=4,
            max_episode_steps=50,
            success_threshold=0.05,
        ),
        FetchTask(
            name="FetchPushDense",
            env_id="FetchPushDense-v3",
            layout=_layout(25),
            action_size=4,
            max_episode_steps=50,
            success_threshold=0.05,
        ),
        FetchTask(
            name="FetchPickAndPlaceDense",
            env_id="FetchPickAndPlaceDense-v3",
            layout=_layout(25),
            action_size=4,
            max_episode_steps=50,
            success_threshold=0.05,
        ),
        FetchTask(
            name="FetchSlideDense",
            env_id="FetchSlideDense-v3",
            layout=_layout(25),
            action_size=4,
            max_episode_steps=50,
            success_threshold=0.05,
        ),
    )
}


def task_names() -> list[str]:
    """Short names of every known task."""
    return list(TASKS)


def fetch_task(name: str) -> FetchTask | None:
    """The Fetch table's row for a short name or Gymnasium id, else ``None``."""
    if name in TASKS:
        return TASKS[name]
    for task in TASKS.values():
        if task.env_id == name:
            return task
    return None


def resolve_fetch_task(name: str | Task) -> FetchTask:
    """A row of the Fetch table (for what only Fetch has: scripted controllers, DDPG+HER, goal presets).

    Raises:
        DatasetError: ``name`` is not a Fetch task.
    """
    if isinstance(name, FetchTask):
        return name
    task = fetch_task(str(getattr(name, "name", name)))
    if task is None:
        known = ", ".join(f"{t.name} ({t.env_id})" for t in TASKS.values())
        raise DatasetError(
            f"unknown task {str(getattr(name, 'name', name))!r} for a Fetch-only step; Fetch tasks: {known}"
        )
    return task


def resolve_task(name: str | Task) -> Task:
    """Look a task up: a Fetch short name or id, or any registered Gymnasium id with Box actions.

    Raises:
        DatasetError: the id is not registered, or its action space is not a bounded Box, or
            its observation space is neither a Box nor a Dict of Boxes (one line, naming the fix).
    """
    if isinstance(name, (FetchTask, GymTask)):
        return name
    task = fetch_task(name)
    if task is not None:
        return task
    return _gym_task(str(name))


def _space_text(space: Any) -> str:
    return type(space).__name__ + (f"{tuple(space.shape)}" if getattr(space, "shape", None) else "")


def register_fetch_envs() -> None:
    """Register gymnasium-robotics' envs with Gymnasium (idempotent; :mod:`autorl.data._envs` makes them)."""
    import warnings

    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


@functools.lru_cache(maxsize=64)
def _gym_task(env_id: str) -> GymTask:
    import gymnasium as gym

    register_fetch_envs()
    try:
        gym.spec(env_id)
    except Exception:
        known = ", ".join(t.name for t in TASKS.values())
        raise DatasetError(
            f"unknown task {env_id!r}: not a Fetch task ({known}) and not a registered Gymnasium id "
            "(e.g. Hopper-v5; check the spelling and the version suffix)"
        ) from None
    try:
        env = gym.make(env_id)
    except Exception as exc:
        raise DatasetError(f"task {env_id}: gymnasium.make failed ({type(exc).__name__}: {exc})") from None
    try:
        act, obs = env.action_space, env.observation_space
        limit = env.spec.max_episode_steps if env.spec is not None else None
    finally:
        env.close()  # type: ignore[no-untyped-call]
    if not isinstance(act, gym.spaces.Box) or len(act.shape) != 1:
        raise DatasetError(
            f"task {env_id}: action space {_space_text(act)} is not a 1-D Box; PLAS needs continuous actions "
            "(pick a continuous-control task)"
        )
    low, high = np.asarray(act.low, np.float64), np.asarray(act.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise DatasetError(f"task {env_id}: action space {act} is unbounded; PLAS needs bounded actions")
    parts: list[tuple[str, int, int]] = []
    if isinstance(obs, gym.spaces.Box):
        parts.append(("observation", 0, int(np.prod(obs.shape or (0,)))))
        is_dict = False
    elif isinstance(obs, gym.spaces.Dict) and all(isinstance(s, gym.spaces.Box) for s in obs.spaces.values()):
        first = [k for k in ("observation", "achieved_goal", "desired_goal") if k in obs.spaces]
        start = 0
        for key in first + [k for k in obs.spaces if k not in first]:
            size = int(np.prod(obs.spaces[key].shape or (0,)))
            parts.append((key, start, start + size))
            start += size
        is_dict = True
    else:
        raise DatasetError(f"task {env_id}: observation space {_space_text(obs)} is neither a Box nor a Dict of Boxes")
    if limit is None:
        raise DatasetError(f"task {env_id}: the env has no max_episode_steps (register it with a TimeLimit)")
    return GymTask(
        name=env_id,
        env_id=env_id,
        parts=tuple(parts),
        dict_observation=is_dict,
        action_size=int(act.shape[0]),
        action_low=tuple(float(x) for x in low),
        action_high=tuple(float(x) for x in high),
        max_episode_steps=int(limit),
    )
