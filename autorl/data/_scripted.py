"""Hand-written Fetch controllers at two noise levels: fast, realistic data for tests and quick studies.

**Not the paper's protocol.** The paper's behaviour policies are SB3 DDPG+HER agents
(Section 4.2, :mod:`autorl.data._ddpg_her`); these controllers only stand in for "expert"
and "medium-expert" so that a dataset of a few hundred episodes collects in seconds.

Each controller is a stateless proportional controller on the dict observation (so it is
picklable and needs no episode state): the phase (approach, descend, grasp, carry, push,
strike) is read off the geometry of the current observation. Noise: Gaussian action noise
plus, with some probability per step, a uniformly random action.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from autorl.data._behaviour import BehaviourPolicy, ObsDict
from autorl.data._tasks import resolve_fetch_task
from autorl.errors import DatasetError

__all__ = ["SCRIPTED_NOISE", "ScriptedBehaviour", "ScriptedNoise", "scripted_behaviours"]

_GAIN = 10.0  # action units per metre of error (Fetch scales actions by 0.05 m per step)


@dataclass(frozen=True, kw_only=True)
class ScriptedNoise:
    """Noise that degrades a controller."""

    sigma: float
    """Standard deviation of Gaussian noise added to the motion components (x, y, z)."""
    random_prob: float
    """Probability per step of replacing the motion with a uniform random one."""


SCRIPTED_NOISE: dict[str, ScriptedNoise] = {
    "expert": ScriptedNoise(sigma=0.05, random_prob=0.0),
    "medium-expert": ScriptedNoise(sigma=0.3, random_prob=0.1),
}
"""The two noise levels standing in for the paper's expert and medium-expert."""


Vec = npt.NDArray[np.float64]


def _towards(target: Vec, pos: Vec, gain: float = _GAIN) -> Vec:
    return np.clip(gain * (target - pos), -1.0, 1.0)


def _reach(o: npt.NDArray[np.float64], dg: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    # a gentle gain: episodes take ~10 steps, like the paper's DDPG+HER data (13 steps on average)
    return np.concatenate([_towards(dg, o[0:3], gain=2.0), [0.0]])


def _push(o: npt.NDArray[np.float64], dg: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    grip, obj = o[0:3], o[3:6]
    d = dg[:2] - obj[:2]
    dist = float(np.linalg.norm(d))
    direction = d / dist if dist > 1e-6 else np.zeros(2)
    behind = np.array([*(obj[:2] - direction * 0.06), obj[2]])
    off_xy = float(np.linalg.norm(grip[:2] - behind[:2]))
    if off_xy > 0.02:
        # get behind the object; stay above it while travelling so it is not knocked away
        hover = behind + np.array([0.0, 0.0, 0.06 if off_xy > 0.04 else 0.0])
        return np.concatenate([_towards(hover, grip), [-1.0]])
    target = np.array([*(dg[:2] - direction * 0.03), obj[2]])
    return np.concatenate([_towards(target, grip, gain=6.0), [-1.0]])


def _pick_and_place(o: npt.NDArray[np.float64], dg: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    grip, obj, rel = o[0:3], o[3:6], o[6:9]
    width = float(o[9] + o[10])
    near = float(np.linalg.norm(rel)) < 0.015
    if near and width < 0.06:
        # grasped (fingers closed on the block): carry it to the goal
        return np.concatenate([_towards(dg, grip), [-1.0]])
    if near:
        return np.array([0.0, 0.0, 0.0, -1.0])  # close the fingers
    if float(np.linalg.norm(rel[:2])) > 0.01:
        above = obj + np.array([0.0, 0.0, 0.05])
        return np.concatenate([_towards(above, grip), [1.0]])
    return np.concatenate([_towards(obj, grip), [1.0]])


def _slide(o: npt.NDArray[np.float64], dg: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    grip, obj = o[0:3], o[3:6]
    velp = o[14:17]
    d = dg[:2] - obj[:2]
    dist = float(np.linalg.norm(d))
    direction = d / dist if dist > 1e-6 else np.zeros(2)
    if float(np.linalg.norm(velp[:2])) > 0.05 * 0.04:  # puck already moving: wait
        return np.zeros(4)
    behind = np.array([*(obj[:2] - direction * 0.05), obj[2]])
    off_xy = float(np.linalg.norm(grip[:2] - behind[:2]))
    if off_xy > 0.01 or abs(grip[2] - obj[2]) > 0.01:
        hover = behind + np.array([0.0, 0.0, 0.05 if off_xy > 0.03 else 0.0])
        return np.concatenate([_towards(hover, grip), [-1.0]])
    strike = min(1.0, 0.25 + 1.4 * dist)  # hit harder for farther goals
    return np.array([*(direction * strike), 0.0, -1.0])


_CONTROLLERS = {
    "FetchReachDense": _reach,
    "FetchPushDense": _push,
    "FetchPickAndPlaceDense": _pick_and_place,
    "FetchSlideDense": _slide,
}


@dataclass(frozen=True, kw_only=True)
class ScriptedBehaviour(BehaviourPolicy):
    """A scripted controller for one task at one noise level (picklable)."""

    name: str
    """``expert`` or ``medium-expert``."""
    task: str
    """Short task name."""
    noise: ScriptedNoise

    def act(self, obs: ObsDict, rng: np.random.Generator) -> npt.NDArray[np.float32]:
        controller = _CONTROLLERS[self.task]
        action = controller(np.asarray(obs["observation"], np.float64), np.asarray(obs["desired_goal"], np.float64))
        # draw both noise terms every step so the random stream does not depend on the branch
        # noise perturbs the motion (x, y, z) only: the gripper command stays the controller's
        gauss = rng.normal(0.0, 1.0, size=3)
        uniform = rng.uniform(-1.0, 1.0, size=3)
        action = action.copy()
        if rng.random() < self.noise.random_prob:
            action[:3] = uniform
        else:
            action[:3] += self.noise.sigma * gauss
        clipped: npt.NDArray[np.float32] = np.clip(action, -1.0, 1.0).astype(np.float32)
        return clipped


def scripted_behaviours(task: str) -> tuple[ScriptedBehaviour, ScriptedBehaviour]:
    """The (expert, medium-expert) scripted pair for ``task``."""
    spec = resolve_fetch_task(task)
    if spec.name not in _CONTROLLERS:
        raise DatasetError(f"no scripted controller for task {spec.name}")
    return (
        ScriptedBehaviour(name="expert", task=spec.name, noise=SCRIPTED_NOISE["expert"]),
        ScriptedBehaviour(name="medium-expert", task=spec.name, noise=SCRIPTED_NOISE["medium-expert"]),
    )
