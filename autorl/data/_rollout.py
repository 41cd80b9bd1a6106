"""Rolling behaviour policies out into an offline dataset (Section 4.2, "Dataset collection Process").

Conversion rules, as in the paper:

* the dict observation is flattened to concat(observation, achieved_goal, desired_goal);
* Fetch dense envs never terminate by themselves: success is read from
  ``info["is_success"]`` and, after at least 2 steps, ends the episode with
  ``terminal=True, timeout=False``;
* an episode that reaches the step limit without success ends ``terminal=False,
  timeout=True``; never both (both rules: :func:`~autorl.data.episode_end`);
* episodes alternate expert / medium-expert, so the mix is 50/50.

Episode ``j`` is fully determined by ``(seed, j)``: its env reset seed and its policy noise
come from ``SeedSequence([seed, j])``, so the dataset is the same whatever the number of
worker processes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from autorl import __version__
from autorl.data._behaviour import BehaviourPolicy
from autorl.data._dataset import DatasetMetadata, OfflineDataset
from autorl.data._envs import flatten_for, make_env
from autorl.data._episodes import task_episode_end
from autorl.data._tasks import Task, resolve_task
from autorl.errors import DatasetError

__all__ = ["EpisodeRecord", "collect_dataset", "rollout_episode"]


@dataclass(frozen=True)
class EpisodeRecord:
    """One rolled-out episode, in dataset order."""

    observations: np.ndarray[Any, np.dtype[np.float32]]
    actions: np.ndarray[Any, np.dtype[np.float32]]
    rewards: np.ndarray[Any, np.dtype[np.float32]]
    success: bool
    final_observation: np.ndarray[Any, np.dtype[np.float32]]
    behaviour: int


def _episode_seeds(seed: int, index: int) -> tuple[int, np.random.Generator]:
    ss = np.random.SeedSequence([seed, index])
    env_seed_ss, policy_ss = ss.spawn(2)
    return int(env_seed_ss.generate_state(1)[0]), np.random.default_rng(policy_ss)


def rollout_episode(
    env: Any, policy: BehaviourPolicy, *, task: Task, env_seed: int, rng: np.random.Generator, behaviour: int
) -> EpisodeRecord:
    """Run one episode of ``policy`` in ``env`` with the task's conversion rules.

    ``success`` is the dataset's ``terminal`` flag: on Fetch the success rule, elsewhere the
    env's ``terminated``.
    """
    obs, _ = env.reset(seed=env_seed)
    observations, actions, rewards = [], [], []
    success = False
    for t in range(task.max_episode_steps):
        action = policy.act(obs, rng)
        observations.append(flatten_for(task, obs))
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(float(reward))
        end = task_episode_end(task, info, steps=t + 1, terminated=terminated, truncated=truncated)
        if end.done:
            success = end.terminal
            break
    return EpisodeRecord(
        observations=np.stack(observations),
        actions=np.stack(actions).astype(np.float32),
        rewards=np.asarray(rewards, dtype=np.float32),
        success=success,
        final_observation=flatten_for(task, obs),
        behaviour=behaviour,
    )


# one env per worker process, created on first use
_WORKER_ENVS: dict[str, Any] = {}


def _collect_chunk(args: tuple[str, Sequence[BehaviourPolicy], int, int, int]) -> list[EpisodeRecord]:
    from autorl._quiet import quiet

    quiet()  # a pool worker started from the Python API imports the env packages afresh
    task_name, behaviours, seed, start, stop = args
    # no torch here: scripted controllers are numpy; SB3 behaviours set their own thread count
    task = resolve_task(task_name)
    env = _WORKER_ENVS.get(task_name)
    if env is None:
        env = _WORKER_ENVS[task_name] = make_env(task)
    out = []
    for j in range(start, stop):
        b = j % len(behaviours)
        env_seed, rng = _episode_seeds(seed, j)
        out.append(rollout_episode(env, behaviours[b], task=task, env_seed=env_seed, rng=rng, behaviour=b))
    return out


def _chunks(n: int, size: int) -> Iterator[tuple[int, int]]:
    for start in range(0, n, size):
        yield start, min(n, start + size)


def collect_dataset(
    *,
    task: str,
    behaviours: Sequence[BehaviourPolicy],
    n_episodes: int,
    seed: int = 0,
    behaviour_policy: str,
    workers: int | None = None,
    progress: bool = True,
    extra: dict[str, Any] | None = None,
) -> OfflineDataset:
    """Roll ``behaviours`` out for ``n_episodes`` episodes (alternating) into an :class:`OfflineDataset`.

    Args:
        task: short name or Gymnasium id.
        behaviours: the policies to mix, e.g. ``(expert, medium_expert)``; episode ``j`` uses
            ``behaviours[j % len(behaviours)]``.
        n_episodes: number of episodes (≥ 1).
        seed: base seed; the result is a pure function of ``(task, behaviours, n_episodes, seed)``.
        behaviour_policy: family label stored in the metadata (``scripted``, ``ddpg-her``).
        workers: worker processes (default: the number of CPUs, at most one per 20 episodes).
        progress: show a progress bar of episodes.
        extra: provenance stored in ``metadata.extra``.

    Example:
        >>> from autorl.data import collect_dataset, scripted_behaviours
        >>> ds = collect_dataset(task="FetchReachDense", behaviours=scripted_behaviours("FetchReachDense"),
        ...                      n_episodes=4, behaviour_policy="scripted", workers=1, progress=False)
        >>> ds.n_episodes
        4
    """
    from tqdm.auto import tqdm

    spec = resolve_task(task)
    if n_episodes < 1:
        raise DatasetError(f"--episodes must be ≥ 1, got {n_episodes}")
    if not behaviours:
        raise DatasetError("at least one behaviour policy is needed")
    if workers is None:
        workers = max(1, min(os.cpu_count() or 1, n_episodes // 20))
    chunk = max(1, min(50, n_episodes // (workers * 4) or 1))
    jobs = [(spec.name, tuple(behaviours), seed, a, b) for a, b in _chunks(n_episodes, chunk)]
    records: list[EpisodeRecord] = []
    bar = tqdm(total=n_episodes, desc=f"collect {spec.name}", unit="ep", disable=not progress)
    try:
        if workers == 1:
            for job in jobs:
                part = _collect_chunk(job)
                records.extend(part)
                bar.update(len(part))
        else:
            ctx = mp.get_context("spawn" if os.name == "nt" else "forkserver")
            with ctx.Pool(workers) as pool:
                for part in pool.imap(_collect_chunk, jobs):
                    records.extend(part)
                    bar.update(len(part))
    finally:
        bar.close()
    lengths = [len(r.rewards) for r in records]
    last = np.cumsum(lengths) - 1
    success = np.asarray([r.success for r in records])
    terminals = np.zeros(int(last[-1]) + 1, np.float32)
    timeouts = np.zeros_like(terminals)
    terminals[last[success]] = 1.0
    timeouts[last[~success]] = 1.0
    meta = DatasetMetadata(
        task=spec.name,
        env_id=spec.env_id,
        layout=spec.layout_dict(),
        behaviours=tuple(b.name for b in behaviours),
        behaviour_policy=behaviour_policy,
        seed=seed,
        generator=f"autorl {__version__}",
        extra=dict(extra or {}),
    )
    ds = OfflineDataset(
        observations=np.concatenate([r.observations for r in records]),
        actions=np.concatenate([r.actions for r in records]),
        rewards=np.concatenate([r.rewards for r in records]),
        terminals=terminals,
        timeouts=timeouts,
        final_observations=np.stack([r.final_observation for r in records]),
        episode_behaviour=np.asarray([r.behaviour for r in records], dtype=np.int16),
        metadata=meta,
    )
    return ds
