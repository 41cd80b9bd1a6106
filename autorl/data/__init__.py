"""Stage 1 of the pipeline: Fetch tasks, behaviour policies, rollouts and offline datasets.

Everything downstream consumes an :class:`OfflineDataset` (flat arrays + metadata) identified
by its :meth:`~OfflineDataset.fingerprint`.
"""

from __future__ import annotations

from autorl.data._behaviour import BehaviourPolicy, ObsDict
from autorl.data._collect import BEHAVIOUR_FAMILIES, behaviours_for, collect_to_file
from autorl.data._dataset import (
    FORMAT_VERSION,
    DatasetMetadata,
    DatasetSummary,
    OfflineDataset,
    load_dataset,
    save_dataset,
    summarize_dataset,
)
from autorl.data._ddpg_her import (
    DDPGHERConfig,
    DDPGHERResult,
    SB3Behaviour,
    ddpg_her_behaviours,
    train_ddpg_her,
    trim_agents,
)
from autorl.data._envs import flatten_for, flatten_observation, make_env, register_fetch_envs
from autorl.data._episodes import MIN_SUCCESS_STEPS, EpisodeEnd, env_episode_end, episode_end, task_episode_end
from autorl.data._import import (
    DataSource,
    check_source,
    import_d3rlpy,
    import_minari,
    import_source,
    import_to_file,
    parse_source,
)
from autorl.data._rollout import collect_dataset, rollout_episode
from autorl.data._scripted import SCRIPTED_NOISE, ScriptedBehaviour, ScriptedNoise, scripted_behaviours
from autorl.data._split import HoldoutSplit, check_split, split_episodes
from autorl.data._synthetic import make_synthetic_dataset
from autorl.data._tasks import TASKS, FetchTask, GymTask, ObservationLayout, Task, resolve_task, task_names

__all__ = [
    "BEHAVIOUR_FAMILIES",
    "FORMAT_VERSION",
    "MIN_SUCCESS_STEPS",
    "SCRIPTED_NOISE",
    "TASKS",
    "BehaviourPolicy",
    "DDPGHERConfig",
    "DDPGHERResult",
    "DataSource",
    "DatasetMetadata",
    "DatasetSummary",
    "EpisodeEnd",
    "FetchTask",
    "GymTask",
    "HoldoutSplit",
    "ObsDict",
    "ObservationLayout",
    "OfflineDataset",
    "SB3Behaviour",
    "ScriptedBehaviour",
    "ScriptedNoise",
    "Task",
    "behaviours_for",
    "check_source",
    "check_split",
    "collect_dataset",
    "collect_to_file",
    "ddpg_her_behaviours",
    "env_episode_end",
    "episode_end",
    "flatten_for",
    "flatten_observation",
    "import_d3rlpy",
    "import_minari",
    "import_source",
    "import_to_file",
    "load_dataset",
    "make_env",
    "make_synthetic_dataset",
    "parse_source",
    "register_fetch_envs",
    "resolve_task",
    "rollout_episode",
    "save_dataset",
    "scripted_behaviours",
    "split_episodes",
    "summarize_dataset",
    "task_episode_end",
    "task_names",
    "train_ddpg_her",
    "trim_agents",
]
