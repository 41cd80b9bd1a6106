"""Creating Fetch environments, with the gymnasium-robotics 1.3.x reset fix applied.

gymnasium-robotics 1.3.0–1.3.1 (the release that d3rlpy 2.8.1's ``gymnasium==1.0.0`` pin
fixes us to) resets Fetch ``-v3`` envs with ``mj_resetData`` only, so every episode starts from
MuJoCo's default arm pose instead of the prepared one: the gripper starts far from its
documented position, near a singular configuration, and barely tracks its commands
(Gymnasium-Robotics issue #251). Upstream fixed it in the ``-v4`` ids (PR #256) by restoring
the saved initial time/qpos/qvel after ``mj_resetData``; :func:`make_env` applies exactly that
fix to the ``-v3`` env it creates. Every stage (rollout, DDPG+HER, evaluation) creates envs
through this module, so data and evaluation see the same dynamics.
"""

from __future__ import annotations

import types
from typing import Any

import numpy as np

from autorl.data._tasks import FetchTask, GymTask, Task, register_fetch_envs, resolve_task

__all__ = ["flatten_for", "flatten_observation", "make_env", "register_fetch_envs"]


def _reset_sim_restoring_initial_state(self: Any) -> bool:
    """``MujocoFetchEnv._reset_sim`` as fixed upstream in PR #256 (Fetch -v4)."""
    mujoco = self._mujoco
    mujoco.mj_resetData(self.model, self.data)
    self.data.time = self.initial_time
    self.data.qpos[:] = np.copy(self.initial_qpos)
    self.data.qvel[:] = np.copy(self.initial_qvel)
    if self.model.na != 0:
        self.data.act[:] = None
    if self.has_object:
        object_xpos = self.initial_gripper_xpos[:2]
        while np.linalg.norm(object_xpos - self.initial_gripper_xpos[:2]) < 0.1:
            object_xpos = self.initial_gripper_xpos[:2] + self.np_random.uniform(
                -self.obj_range, self.obj_range, size=2
            )
        object_qpos = self._utils.get_joint_qpos(self.model, self.data, "object0:joint")
        object_qpos[:2] = object_xpos
        self._utils.set_joint_qpos(self.model, self.data, "object0:joint", object_qpos)
    mujoco.mj_forward(self.model, self.data)
    return True


def make_env(task: str | Task, **kwargs: Any) -> Any:
    """``gymnasium.make`` the task's env: Fetch with the reset fix, others with [-1, 1] actions.

    Args:
        task: short name, Gymnasium id, or a resolved task.
        **kwargs: forwarded to ``gymnasium.make`` (e.g. ``max_episode_steps``).
    """
    import gymnasium as gym

    spec = resolve_task(task)
    register_fetch_envs()
    env = gym.make(spec.env_id, **kwargs)
    if isinstance(spec, GymTask):
        if spec.needs_rescale:  # autorl acts in [-1, 1]; the env gets its own bounds
            env = gym.wrappers.RescaleAction(env, np.float32(-1.0), np.float32(1.0))
        return env
    base: Any = env.unwrapped
    if hasattr(base, "initial_qpos") and hasattr(base, "_mujoco"):
        base._reset_sim = types.MethodType(_reset_sim_restoring_initial_state, base)
    return env


def flatten_observation(obs: dict[str, Any]) -> np.ndarray[Any, np.dtype[np.float32]]:
    """concat(observation, achieved_goal, desired_goal) along the last axis, as float32."""
    return np.concatenate(
        [np.asarray(obs["observation"]), np.asarray(obs["achieved_goal"]), np.asarray(obs["desired_goal"])],
        axis=-1,
    ).astype(np.float32)


def flatten_for(task: Task, obs: Any) -> np.ndarray[Any, np.dtype[np.float32]]:
    """The flat state of one observation of ``task`` (Fetch: its concatenation rule; others: their recorded layout)."""
    if isinstance(task, FetchTask):
        return flatten_observation(obs)
    if task.dict_observation:
        return np.concatenate([np.asarray(obs[k], dtype=np.float32) for k, _a, _b in task.parts], axis=-1)
    return np.asarray(obs, dtype=np.float32).reshape(-1)
