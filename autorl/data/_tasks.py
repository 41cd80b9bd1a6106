"""The Fetch task table: Gymnasium ids, flat-state layout, action size, limits.

The flat state that every later stage sees is ``concat(observation, achieved_goal,
desired_goal)`` (Section 4.2, "Dataset collection Process"); :class:`ObservationLayout` holds
the slices of each part so that distillation can read goals back out of a flat state.
"""

from __future__ import annotations

from dataclasses import dataclass

from autorl.errors import DatasetError

__all__ = ["TASKS", "FetchTask", "ObservationLayout", "resolve_task", "task_names"]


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


def resolve_task(name: str) -> FetchTask:
    """Look a task up by short name (``FetchReachDense``) or Gymnasium id (``FetchReachDense-v3``).

    Raises:
        DatasetError: the name is not in the task table.
    """
    if name in TASKS:
        return TASKS[name]
    for task in TASKS.values():
        if task.env_id == name:
            return task
    known = ", ".join(f"{t.name} ({t.env_id})" for t in TASKS.values())
    raise DatasetError(f"unknown task {name!r}; known tasks: {known}")
