"""One entry point from "task + behaviour family" to a dataset file, shared by every caller.

``autorl collect``, a study spec's ``dataset.collect`` and a reproduction spec all go through
:func:`collect_to_file`, so the behaviour families are resolved in one place.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from autorl.data._behaviour import BehaviourPolicy
from autorl.data._dataset import OfflineDataset, save_dataset
from autorl.data._rollout import collect_dataset
from autorl.data._scripted import scripted_behaviours
from autorl.data._tasks import FetchTask, resolve_task
from autorl.errors import DatasetError

if TYPE_CHECKING:
    from autorl.data._ddpg_her import DDPGHERConfig

__all__ = ["BEHAVIOUR_FAMILIES", "behaviours_for", "collect_to_file"]

BEHAVIOUR_FAMILIES = ("scripted", "ddpg-her", "sac")
SCRIPTED_NOTE = "scripted controllers: not the paper's DDPG+HER protocol (Section 4.2)"


def behaviours_for(
    task: str,
    behaviour: str,
    *,
    agents_dir: str | os.PathLike[str] | None = None,
    timesteps: int | None = None,
    ddpg_her: DDPGHERConfig | None = None,
    progress: bool = True,
) -> tuple[Sequence[BehaviourPolicy], dict[str, Any]]:
    """The (expert, medium-expert) pair of a behaviour family, and provenance for the metadata.

    ``ddpg-her`` trains (or resumes, or reuses) the two SB3 agents in ``agents_dir``; ``sac``
    (non-Fetch tasks) trains one SAC agent there and uses a medium and its last checkpoint.
    ``ddpg_her``: that family's training settings (default: the paper's); ``timesteps`` caps them.
    """
    spec = resolve_task(task)
    if behaviour == "sac":
        from autorl.data._sac import SACConfig, sac_behaviours

        if agents_dir is None:
            raise DatasetError("sac needs a directory for its agent (--models-dir)")
        sac = SACConfig.for_dir(Path(agents_dir), total_timesteps=timesteps)
        return sac_behaviours(spec, sac, out_dir=Path(agents_dir), progress=progress)
    if not isinstance(spec, FetchTask):
        raise DatasetError(
            f"behaviour {behaviour!r} is for the Fetch tasks; collect {spec.name} with behaviour sac "
            "(or import a dataset: autorl dataset import)"
        )
    if behaviour == "scripted":
        return scripted_behaviours(spec.name), {"note": SCRIPTED_NOTE}
    if behaviour == "ddpg-her":
        from autorl.data._ddpg_her import DDPGHERConfig, ddpg_her_behaviours

        if agents_dir is None:
            raise DatasetError("ddpg-her needs a directory for its agents (--models-dir)")
        config = ddpg_her or DDPGHERConfig()
        if timesteps is not None:
            config = dataclasses.replace(config, total_timesteps=timesteps)
        pair = ddpg_her_behaviours(spec.name, config, out_dir=Path(agents_dir), progress=progress)
        return pair, {"agents_dir": str(agents_dir)}
    raise DatasetError(f"behaviour must be one of {', '.join(BEHAVIOUR_FAMILIES)}, got {behaviour!r}")


def collect_to_file(
    path: str | os.PathLike[str],
    *,
    task: str,
    behaviour: str,
    n_episodes: int,
    seed: int = 0,
    workers: int | None = None,
    timesteps: int | None = None,
    agents_dir: str | os.PathLike[str] | None = None,
    ddpg_her: DDPGHERConfig | None = None,
    progress: bool = True,
    extra: dict[str, Any] | None = None,
) -> OfflineDataset:
    """Collect ``n_episodes`` of ``behaviour`` on ``task`` and save them atomically at ``path``.

    ``agents_dir`` defaults to ``<path stem>-agents`` next to the file (ddpg-her only).
    """
    out = Path(path)
    agents = agents_dir if agents_dir is not None else out.with_name(out.stem + "-agents")
    behaviours, provenance = behaviours_for(
        task, behaviour, agents_dir=agents, timesteps=timesteps, ddpg_her=ddpg_her, progress=progress
    )
    ds = collect_dataset(
        task=task,
        behaviours=behaviours,
        n_episodes=n_episodes,
        seed=seed,
        behaviour_policy=behaviour,
        workers=workers,
        progress=progress,
        extra={**provenance, **(extra or {})},
    )
    save_dataset(ds, out)
    return ds
