"""Hand-built episodes for distillation tests: every reward, state and success is chosen.

Imported by the tests as ``tests.distill.distill_helpers`` (tests/ is a package)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from autorl.data import DatasetMetadata, OfflineDataset, resolve_task

TASK = resolve_task("FetchReachDense")  # state 16 = obs 10 + achieved 3 + desired 3; action 4
AG = slice(*TASK.layout.achieved_goal)
DG = slice(*TASK.layout.desired_goal)


@dataclass(frozen=True, kw_only=True)
class Ep:
    """One episode: per-step rewards, success, and either explicit states or a seed for random ones."""

    rewards: Sequence[float]
    success: bool = False
    seed: int = 0
    observations: np.ndarray | None = None
    actions: np.ndarray | None = None

    @property
    def length(self) -> int:
        return len(self.rewards)


def build_dataset(episodes: Sequence[Ep]) -> OfflineDataset:
    """An OfflineDataset with exactly these episodes (success: final ‖ag − dg‖ = 0.01, else 1.0)."""
    obs, act, rew, term, tout, final = [], [], [], [], [], []
    for ep in episodes:
        rng = np.random.default_rng(ep.seed)
        n = ep.length
        o = ep.observations if ep.observations is not None else rng.normal(size=(n, TASK.state_size))
        a = ep.actions if ep.actions is not None else rng.uniform(-1, 1, size=(n, TASK.action_size))
        f = rng.normal(size=TASK.state_size)
        f[DG] = f[AG] + np.array([0.01 if ep.success else 1.0, 0.0, 0.0])
        t, to = np.zeros(n), np.zeros(n)
        (t if ep.success else to)[-1] = 1.0
        obs.append(np.asarray(o, np.float32))
        act.append(np.asarray(a, np.float32))
        rew.append(np.asarray(ep.rewards, np.float32))
        term.append(t)
        tout.append(to)
        final.append(f)
    meta = DatasetMetadata(
        task=TASK.name,
        env_id=TASK.env_id,
        layout=TASK.layout.to_dict(),
        behaviours=("expert",),
        behaviour_policy="synthetic",
        seed=0,
        generator="tests",
    )
    return OfflineDataset(
        observations=np.concatenate(obs),
        actions=np.concatenate(act),
        rewards=np.concatenate(rew),
        terminals=np.concatenate(term).astype(np.float32),
        timeouts=np.concatenate(tout).astype(np.float32),
        final_observations=np.stack(final).astype(np.float32),
        episode_behaviour=np.zeros(len(episodes), np.int16),
        metadata=meta,
    )


def six_episodes() -> OfflineDataset:
    """The worked example of the tests (see test_distill.py).

    ep0 success, TQ −3; ep1 fail, TQ −1; ep2 one step (short); ep3 a copy of ep0's states and
    actions (duplicate) with other rewards; ep4 success, TQ −2; ep5 fail, TQ −4.
    """
    ep0 = Ep(rewards=[-1.0, -1.0, -1.0], success=True, seed=10)
    dup = build_dataset([ep0])
    return build_dataset(
        [
            ep0,
            Ep(rewards=[-0.5, -0.25, -0.25], seed=11),
            Ep(rewards=[5.0], success=True, seed=12),
            Ep(rewards=[9.0, 9.0, 9.0], success=True, observations=dup.observations, actions=dup.actions),
            Ep(rewards=[-0.5, -0.5, -0.5, -0.5], success=True, seed=14),
            Ep(rewards=[-2.0, -1.0, -1.0], seed=15),
        ]
    )
