"""Any Gymnasium task with a bounded Box action space (issue 15): resolved from the env's own spaces."""

from __future__ import annotations

import numpy as np
import pytest

from autorl.data import FetchTask, GymTask, flatten_for, make_env, resolve_task, task_episode_end
from autorl.errors import DatasetError


def test_a_mujoco_task_is_read_from_its_env() -> None:
    task = resolve_task("Hopper-v5")
    assert isinstance(task, GymTask)
    assert (task.state_size, task.action_size, task.max_episode_steps) == (11, 3, 1000)
    assert task.goal_layout is None and task.layout_dict() == {"observation": [0, 11]}
    assert resolve_task("Hopper-v5") is task  # read once per process


def test_fetch_ids_still_come_from_the_table() -> None:
    assert isinstance(resolve_task("FetchReachDense-v3"), FetchTask)


@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("CartPole-v1", "action space Discrete is not a 1-D Box; PLAS needs continuous actions"),
        ("Hoper-v5", "not a registered Gymnasium id"),
    ],
)
def test_unusable_tasks_are_refused_in_one_line(name: str, words: str) -> None:
    with pytest.raises(DatasetError, match=words) as info:
        resolve_task(name)
    assert "\n" not in str(info.value)


def test_actions_outside_unit_bounds_are_rescaled_by_the_env() -> None:
    task = resolve_task("InvertedPendulum-v5")  # actions in [-3, 3]
    assert isinstance(task, GymTask) and task.needs_rescale and task.action_low == (-3.0,)
    env = make_env(task)
    assert (float(env.action_space.low[0]), float(env.action_space.high[0])) == (-1.0, 1.0)
    env.reset(seed=0)
    assert env.unwrapped.data.ctrl is not None
    env.step(np.array([1.0], np.float32))
    np.testing.assert_allclose(env.unwrapped.data.ctrl, [3.0])  # +1 in autorl's space is the env's +3
    env.close()


def test_dict_observations_keep_their_goal_slices() -> None:
    """A non-Fetch goal-conditioned env (PointMaze): observation, achieved_goal, desired_goal first."""
    task = resolve_task("PointMaze_UMaze-v3")
    assert isinstance(task, GymTask) and task.dict_observation
    goals = task.goal_layout
    assert goals is not None and goals.achieved_goal == (4, 6) and goals.desired_goal == (6, 8)
    env = make_env(task)
    obs, _ = env.reset(seed=0)
    flat = flatten_for(task, obs)
    np.testing.assert_allclose(flat[4:6], obs["achieved_goal"], rtol=1e-6)
    env.close()


def test_episodes_end_as_the_env_says() -> None:
    task = resolve_task("Hopper-v5")
    assert task_episode_end(task, {}, steps=5, terminated=True, truncated=False) == (True, False)
    assert task_episode_end(task, {}, steps=1000, terminated=False, truncated=True) == (False, True)
    assert task_episode_end(task, {"is_success": 1.0}, steps=5, terminated=False, truncated=False) == (False, False)
    fetch = resolve_task("FetchReachDense")
    assert task_episode_end(fetch, {"is_success": 1.0}, steps=5, terminated=False, truncated=False) == (True, False)
