"""The ``ddpg-her`` behaviour policies of the rollout: :class:`SB3Behaviour`, :func:`ddpg_her_behaviours`.

This module owns what the rollout sees of the family: a trained checkpoint wrapped as a
picklable :class:`~autorl.data.BehaviourPolicy` that loads its model lazily in each worker
process and acts deterministically, and the (expert, medium-expert) pair, trained first unless
``out_dir`` already has it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from autorl.data._behaviour import ObsDict
from autorl.data._ddpg_her._config import DDPGHERConfig
from autorl.data._ddpg_her._sb3 import _load_policy_model
from autorl.data._ddpg_her._trainer import train_ddpg_her
from autorl.data._tasks import FetchTask

__all__ = ["SB3Behaviour", "ddpg_her_behaviours"]


class SB3Behaviour:
    """A trained SB3 policy as a :class:`~autorl.data.BehaviourPolicy` (Section 4.2).

    Picklable: only the checkpoint path and the name travel to rollout workers; the model is
    loaded lazily on the first :meth:`act` in each process (and cached per process). Acting is
    ``model.predict(obs, deterministic=True)``; ``rng`` is unused, so the policy is a pure
    function of the observation.

    Example:
        >>> expert = SB3Behaviour(name="expert", checkpoint="agents/reach/checkpoints/ckpt_0000008000.zip")
        >>> import pickle; pickle.loads(pickle.dumps(expert)).name
        'expert'
    """

    name: str
    """``expert`` or ``medium-expert``."""

    def __init__(self, *, name: str, checkpoint: str | Path, torch_threads: int | None = 1) -> None:
        """
        Args:
            name: label stored per episode.
            checkpoint: SB3 zip written by :func:`train_ddpg_her`.
            torch_threads: ``torch.set_num_threads`` applied when the model is first loaded in a
                process (``None``: leave it).
        """
        self.name = name
        self.checkpoint = Path(checkpoint)
        self.torch_threads = torch_threads
        self._model: Any = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_model"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def __repr__(self) -> str:
        return f"SB3Behaviour(name={self.name!r}, checkpoint={str(self.checkpoint)!r})"

    def _get_model(self) -> Any:
        if self._model is None:
            if self.torch_threads is not None:
                import torch

                torch.set_num_threads(self.torch_threads)
            self._model = _load_policy_model(self.checkpoint)
        return self._model

    def act(self, obs: ObsDict, rng: np.random.Generator) -> npt.NDArray[np.float32]:
        """Deterministic action in [-1, 1]^4 for one dict observation (``rng`` is unused).

        Raises:
            DatasetError: the checkpoint is missing or not loadable.
        """
        action, _ = self._get_model().predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float32).reshape(-1)


def ddpg_her_behaviours(
    task: str | FetchTask,
    config: DDPGHERConfig | None = None,
    *,
    out_dir: str | Path,
    progress: bool = True,
) -> tuple[SB3Behaviour, SB3Behaviour]:
    """(expert, medium-expert) for the rollout, training them first unless ``out_dir`` has them.

    Args:
        task: short name, Gymnasium id or :class:`FetchTask`.
        config: training settings (default :class:`DDPGHERConfig`).
        out_dir: training directory (resumed / reused, see :func:`train_ddpg_her`).
        progress: show the training progress bar.

    Raises:
        TrainingError: as :func:`train_ddpg_her`.

    Example:
        >>> expert, medium = ddpg_her_behaviours("FetchReachDense", out_dir="agents/reach")  # doctest: +SKIP
        >>> expert.name, medium.name  # doctest: +SKIP
        ('expert', 'medium-expert')
    """
    result = train_ddpg_her(task, config, out_dir=out_dir, progress=progress, resume=True)
    threads = (config or DDPGHERConfig()).torch_threads
    return (
        SB3Behaviour(name="expert", checkpoint=result.expert_checkpoint, torch_threads=threads),
        SB3Behaviour(name="medium-expert", checkpoint=result.medium_checkpoint, torch_threads=threads),
    )
