"""Rollouts follow the paper's conversion rules and are deterministic for a seed."""

from __future__ import annotations

import numpy as np
import pytest

from autorl.data import MIN_SUCCESS_STEPS, collect_dataset, resolve_task, scripted_behaviours


def _collect(task: str, n: int, seed: int = 0, workers: int = 1):  # type: ignore[no-untyped-def]
    return collect_dataset(
        task=task,
        behaviours=scripted_behaviours(task),
        n_episodes=n,
        seed=seed,
        behaviour_policy="scripted",
        workers=workers,
        progress=False,
    )


def test_conversion_rules_on_reach() -> None:
    ds = _collect("FetchReachDense", 12)
    task = resolve_task("FetchReachDense")
    assert ds.n_episodes == 12
    ends = ds.episode_ends - 1
    # each episode ends exactly one way, and only at its last step
    assert np.all((ds.terminals[ends] > 0) ^ (ds.timeouts[ends] > 0))
    assert ds.terminals.sum() + ds.timeouts.sum() == ds.n_episodes
    lengths = ds.episode_lengths
    assert lengths.max() <= task.max_episode_steps
    assert np.all(lengths[ds.episode_success] >= MIN_SUCCESS_STEPS)
    assert np.all(lengths[~ds.episode_success] == task.max_episode_steps)
    # success means the final (post-action) achieved goal is within the threshold
    ag = slice(*task.layout.achieved_goal)
    dg = slice(*task.layout.desired_goal)
    dist = np.linalg.norm(ds.final_observations[:, ag] - ds.final_observations[:, dg], axis=1)
    assert np.all(dist[ds.episode_success] <= task.success_threshold)
    # 50/50 behaviour mix
    assert np.bincount(ds.episode_behaviour).tolist() == [6, 6]
    # the flat state is concat(observation, achieved_goal, desired_goal): goal constant in an episode
    s, e = ds.episode_starts[0], ds.episode_ends[0]
    assert np.ptp(ds.observations[s:e, dg], axis=0).max() == 0.0


def test_deterministic_for_a_seed_and_independent_of_workers() -> None:
    a = _collect("FetchReachDense", 6, seed=3, workers=1)
    b = _collect("FetchReachDense", 6, seed=3, workers=2)
    c = _collect("FetchReachDense", 6, seed=4, workers=1)
    assert a.fingerprint() == b.fingerprint()
    assert a.fingerprint() != c.fingerprint()


@pytest.mark.parametrize("task", ["FetchPushDense", "FetchPickAndPlaceDense", "FetchSlideDense"])
def test_every_task_collects_with_scripted(task: str) -> None:
    ds = _collect(task, 2)
    ds.validate()
    assert ds.observations.shape[1] == 31
