"""Tiny synthetic datasets with the real task layout, for tests and examples.

No simulator involved: states are random walks, achieved goals drift towards desired goals,
and a fraction of episodes end in success, so every downstream stage can be exercised in
milliseconds (the d3rlpy test-suite habit of 4 episodes × 25 steps of random data).
"""

from __future__ import annotations

import numpy as np

from autorl import __version__
from autorl.data._dataset import DatasetMetadata, OfflineDataset
from autorl.data._tasks import resolve_fetch_task

__all__ = ["make_synthetic_dataset"]


def make_synthetic_dataset(
    *,
    task: str = "FetchReachDense",
    n_episodes: int = 8,
    max_length: int = 25,
    min_length: int = 5,
    success_fraction: float = 0.5,
    seed: int = 0,
) -> OfflineDataset:
    """Random episodes shaped like ``task``'s data; successes end ``terminal``, the rest ``timeout``."""
    spec = resolve_fetch_task(task)
    rng = np.random.default_rng(seed)
    s_dim, a_dim = spec.state_size, spec.action_size
    ag0, ag1 = spec.layout.achieved_goal
    dg0, dg1 = spec.layout.desired_goal
    obs, act, rew, term, tout, final, beh = [], [], [], [], [], [], []
    for e in range(n_episodes):
        success = rng.random() < success_fraction
        length = int(rng.integers(min_length, max_length + 1)) if success else max_length
        start = rng.normal(size=s_dim).astype(np.float32) * 0.1
        steps = rng.normal(size=(length + 1, s_dim)).astype(np.float32) * 0.01
        states = start + np.cumsum(steps, axis=0)
        goal = states[0, dg0:dg1].copy()
        states[:, dg0:dg1] = goal
        # achieved goal moves linearly towards the goal; success episodes get there
        frac = np.linspace(0.0, 1.0 if success else 0.5, length + 1)[:, None]
        states[:, ag0:ag1] = (1 - frac) * states[0, ag0:ag1] + frac * goal
        dist = np.linalg.norm(states[1:, ag0:ag1] - goal, axis=1)
        obs.append(states[:-1])
        final.append(states[-1])
        act.append(np.clip(rng.normal(size=(length, a_dim)), -1, 1).astype(np.float32))
        rew.append((-dist).astype(np.float32))
        t = np.zeros(length, np.float32)
        o = np.zeros(length, np.float32)
        (t if success else o)[-1] = 1.0
        term.append(t)
        tout.append(o)
        beh.append(e % 2)
    meta = DatasetMetadata(
        task=spec.name,
        env_id=spec.env_id,
        layout=spec.layout.to_dict(),
        behaviours=("expert", "medium-expert"),
        behaviour_policy="synthetic",
        seed=seed,
        generator=f"autorl {__version__}",
    )
    return OfflineDataset(
        observations=np.concatenate(obs).astype(np.float32),
        actions=np.concatenate(act),
        rewards=np.concatenate(rew),
        terminals=np.concatenate(term),
        timeouts=np.concatenate(tout),
        final_observations=np.stack(final).astype(np.float32),
        episode_behaviour=np.asarray(beh, dtype=np.int16),
        metadata=meta,
    )
