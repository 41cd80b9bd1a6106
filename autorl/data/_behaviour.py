"""Behaviour policies that generate offline data.

A behaviour policy acts in a single Gymnasium-Robotics Fetch env: it maps the env's dict
observation to an action in [-1, 1]^4. Two families exist:

* ``scripted`` (:mod:`autorl.data._scripted`): hand-written controllers at two noise levels
  standing in for expert and medium-expert. **Not the paper's protocol**; it exists so that
  tests and quick studies get realistic data in seconds.
* ``ddpg-her`` (:mod:`autorl.data._ddpg_her`): Stable-Baselines3 DDPG + HER trained as in the
  paper's Section 4.2; the expert and the medium-expert checkpoint.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = ["BehaviourPolicy", "ObsDict"]

ObsDict = dict[str, npt.NDArray[np.float64]]
"""A Fetch observation: ``observation``, ``achieved_goal``, ``desired_goal``."""


@runtime_checkable
class BehaviourPolicy(Protocol):
    """Something that acts in a Fetch env; must be picklable (rollouts run in worker processes)."""

    name: str
    """Label stored per episode (``expert``, ``medium-expert``)."""

    def act(self, obs: ObsDict, rng: np.random.Generator) -> npt.NDArray[np.float32]:
        """Action for one observation; all randomness must come from ``rng`` (determinism)."""
        ...
