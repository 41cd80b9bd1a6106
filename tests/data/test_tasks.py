from __future__ import annotations

import pytest

from autorl.data import TASKS, make_env, resolve_task
from autorl.errors import DatasetError


@pytest.mark.parametrize("name", list(TASKS))
def test_task_table_matches_the_real_env(name: str) -> None:
    task = TASKS[name]
    assert resolve_task(task.env_id) is task
    env = make_env(task)
    obs, _ = env.reset(seed=0)
    lay = task.layout
    assert obs["observation"].shape == (lay.observation[1] - lay.observation[0],)
    assert obs["achieved_goal"].shape == (3,)
    assert obs["desired_goal"].shape == (3,)
    assert env.action_space.shape == (task.action_size,)
    assert env.spec.max_episode_steps == task.max_episode_steps
    assert env.unwrapped.distance_threshold == task.success_threshold
    env.close()


def test_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(DatasetError, match="FetchReachDense"):
        resolve_task("FetchReach")


def test_reset_fix_restores_the_prepared_arm_pose() -> None:
    """gymnasium-robotics 1.3.x resets Fetch-v3 to MuJoCo's default pose (issue #251); we fix it."""
    import numpy as np

    env = make_env("FetchReachDense")
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_allclose(obs["observation"][:3], env.unwrapped.initial_gripper_xpos, atol=1e-4)
    env.close()
