"""Datasets from elsewhere: local Minari datasets and d3rlpy MDPDataset files → :class:`OfflineDataset`.

Everything downstream sees one :class:`~autorl.data.OfflineDataset`, fingerprinted over the
converted arrays, whatever the source. The conversion, per episode:

* **observations** are flattened with the task's recorded layout (:class:`~autorl.data.GymTask`:
  a ``Dict`` is concatenated as ``observation, achieved_goal, desired_goal`` first, then its
  other keys), so goal-conditioned data keeps its goal slices and Algorithm 1's success term;
  without goals the term is off (``metadata.extra["success_term"] = false``);
* **actions** are mapped to [-1, 1] from the env's bounds where those differ (the evaluation env
  is rescaled the same way, :func:`~autorl.data.make_env`); out-of-bound values are clipped and
  counted;
* **episode ends**: on Fetch tasks the dataset contract's success rule (success, read as the
  env computes it: ‖achieved − desired goal‖ < threshold after ≥ 2 steps, ends the episode
  ``terminal``; else ``timeout``); on other tasks as the source says (terminated → ``terminal``,
  anything else → ``timeout``);
* **final observation**: Minari stores the observation after the last action; d3rlpy does not,
  so its last observation stands in (``metadata.extra["final_observation"] = "last"``).

Minari datasets are read from local storage only (``MINARI_DATASETS_PATH``, default
``~/.minari/datasets``): autorl never downloads anything at run time. Reading needs only
``minari`` and h5py.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from autorl import __version__
from autorl.data._dataset import DatasetMetadata, OfflineDataset, load_dataset, save_dataset
from autorl.data._episodes import MIN_SUCCESS_STEPS
from autorl.data._tasks import FetchTask, Task, resolve_task
from autorl.errors import DatasetError

__all__ = ["DataSource", "import_d3rlpy", "import_minari", "import_to_file", "minari_root", "parse_source"]


@dataclass(frozen=True, kw_only=True)
class DataSource:
    """Where D_full comes from when it is not collected: a local Minari id or a d3rlpy file."""

    kind: Literal["minari", "d3rlpy"]
    ref: str
    """The Minari dataset id (``mujoco/hopper/medium-v0``) or the d3rlpy file's path."""

    def to_dict(self) -> dict[str, str]:
        return {self.kind: self.ref}

    def __str__(self) -> str:
        return f"{self.kind}:{self.ref}"


def parse_source(text: str) -> DataSource:
    """``minari:ID`` or ``d3rlpy:PATH`` (a bare path ending in .h5/.hdf5/.d3 is a d3rlpy file)."""
    kind, sep, ref = text.partition(":")
    if sep and kind in ("minari", "d3rlpy") and ref:
        return DataSource(kind=kind, ref=ref)  # type: ignore[arg-type]
    if text.endswith((".h5", ".hdf5")):
        return DataSource(kind="d3rlpy", ref=text)
    raise DatasetError(f"source {text!r}: give minari:DATASET_ID or d3rlpy:PATH (a d3rlpy MDPDataset .h5 file)")


def minari_root() -> Path:
    """Minari's local storage (``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``)."""
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")


def check_source(source: DataSource) -> None:
    """Refuse a source that is not there, without reading it (no download, nothing written)."""
    if source.kind == "minari":
        try:
            import minari
        except ImportError:
            raise DatasetError("dataset.minari: the minari package is not installed (pip install minari)") from None
        local = minari.list_local_datasets()
        if source.ref not in local:
            raise DatasetError(
                f"minari dataset {source.ref!r} is not in local Minari storage ({minari_root()}); autorl never "
                "downloads: create it there with minari.DataCollector, or copy it and set MINARI_DATASETS_PATH"
            )
    elif not Path(source.ref).is_file():
        raise DatasetError(f"dataset.d3rlpy: {source.ref}: no such file")


# -- per-episode conversion -----------------------------------------------------------------
@dataclass
class _Episode:
    obs: np.ndarray[Any, Any]  # (T + 1, D): the last row is the state after the last action
    actions: np.ndarray[Any, Any]
    rewards: np.ndarray[Any, Any]
    terminated: bool


def _to_unit(actions: np.ndarray[Any, Any], task: Task) -> tuple[np.ndarray[Any, Any], int]:
    a = np.asarray(actions, dtype=np.float64).reshape(len(actions), -1)
    low = np.asarray(getattr(task, "action_low", (-1.0,) * task.action_size))
    high = np.asarray(getattr(task, "action_high", (1.0,) * task.action_size))
    if a.shape[1] == task.action_size and (np.any(low != -1.0) or np.any(high != 1.0)):
        a = 2.0 * (a - low) / (high - low) - 1.0
    clipped = int(np.count_nonzero((a < -1.0) | (a > 1.0)))
    return np.clip(a, -1.0, 1.0).astype(np.float32), clipped


def _assemble(
    episodes: Iterable[_Episode], *, task: Task, label: str, family: str, extra: dict[str, Any], source: str
) -> OfflineDataset:
    obs_l, act_l, rew_l, term_l, tout_l, final_l = [], [], [], [], [], []
    clipped = 0
    for ep in episodes:
        t_len = len(ep.actions)
        if t_len == 0:
            continue
        obs = np.asarray(ep.obs, dtype=np.float32).reshape(t_len + 1, -1)
        if obs.shape[1] != task.state_size:
            raise DatasetError(
                f"{source}: observation width {obs.shape[1]} does not match task {task.name} (its env observes "
                f"{task.state_size} values); is this dataset for another task?"
            )
        actions, n_clip = _to_unit(ep.actions, task)
        if actions.shape[1] != task.action_size:
            raise DatasetError(
                f"{source}: action width {actions.shape[1]} does not match task {task.name} "
                f"(expected {task.action_size})"
            )
        clipped += n_clip
        rewards = np.asarray(ep.rewards, dtype=np.float32).reshape(-1)
        terminal = bool(ep.terminated)
        if isinstance(task, FetchTask):  # the dataset contract: success ends the episode
            (a0, a1), (d0, d1) = task.layout.achieved_goal, task.layout.desired_goal
            dist = np.linalg.norm(obs[1:, a0:a1] - obs[1:, d0:d1], axis=1)
            hits = np.flatnonzero((dist < task.success_threshold) & (np.arange(1, t_len + 1) >= MIN_SUCCESS_STEPS))
            terminal = bool(hits.size)
            if terminal:
                t_len = int(hits[0]) + 1
        obs_l.append(obs[:t_len])
        final_l.append(obs[t_len])
        act_l.append(actions[:t_len])
        rew_l.append(rewards[:t_len])
        term = np.zeros(t_len, np.float32)
        tout = np.zeros(t_len, np.float32)
        (term if terminal else tout)[-1] = 1.0
        term_l.append(term)
        tout_l.append(tout)
    if not obs_l:
        raise DatasetError(f"{source}: holds no episode with at least one step")
    goals = task.goal_layout is not None
    meta = DatasetMetadata(
        task=task.name,
        env_id=task.env_id,
        layout=task.layout_dict(),
        behaviours=(label,),
        behaviour_policy=family,
        seed=0,
        generator=f"autorl {__version__} import",
        extra={**extra, "success_term": goals, "actions_clipped": clipped},
    )
    return OfflineDataset(
        observations=np.concatenate(obs_l),
        actions=np.concatenate(act_l),
        rewards=np.concatenate(rew_l),
        terminals=np.concatenate(term_l),
        timeouts=np.concatenate(tout_l),
        final_observations=np.stack(final_l),
        episode_behaviour=np.zeros(len(obs_l), dtype=np.int16),
        metadata=meta,
    )


def _flat(task: Task, obs: Any) -> np.ndarray[Any, Any]:
    if isinstance(obs, dict):
        if isinstance(task, FetchTask):
            keys = ["observation", "achieved_goal", "desired_goal"]
        else:
            keys = [k for k, _a, _b in task.parts]
        missing = [k for k in keys if k not in obs]
        if missing:
            raise DatasetError(f"observations lack the key(s) {', '.join(missing)} that task {task.name} observes")
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(len(obs[k]), -1) for k in keys], axis=1)
    return np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)


def import_minari(dataset_id: str, *, task: str | Task | None = None) -> OfflineDataset:
    """A local Minari dataset as an :class:`OfflineDataset` (never downloaded).

    Args:
        dataset_id: the Minari id, e.g. ``mujoco/hopper/medium-v0``.
        task: the task to evaluate on (default: the dataset's own ``env_spec`` id).

    Raises:
        DatasetError: not in local storage, no env spec and no ``task``, or the widths do not
            match the task.
    """
    source = DataSource(kind="minari", ref=dataset_id)
    check_source(source)
    import minari

    ds = minari.load_dataset(dataset_id)
    env_id = ds.env_spec.id if ds.env_spec is not None else None
    if task is None and env_id is None:
        raise DatasetError(f"minari {dataset_id}: the dataset names no env; give the task (--task / task:)")
    spec = resolve_task(task if task is not None else str(env_id))

    def episodes() -> Iterable[_Episode]:
        for ep in ds.iterate_episodes():
            yield _Episode(
                obs=_flat(spec, ep.observations),
                actions=np.asarray(ep.actions),
                rewards=np.asarray(ep.rewards),
                terminated=bool(np.asarray(ep.terminations)[-1]) if len(ep.actions) else False,
            )

    meta = ds.storage.metadata
    extra = {
        "source": source.to_dict(),
        "minari": {
            "env_id": env_id,
            "algorithm_name": meta.get("algorithm_name"),
            "minari_version": meta.get("minari_version"),
            "total_episodes": int(ds.total_episodes),
        },
        "final_observation": "recorded",
    }
    label = str(meta.get("algorithm_name") or "minari")
    return _assemble(episodes(), task=spec, label=label, family="minari", extra=extra, source=f"minari {dataset_id}")


def import_d3rlpy(path: str | os.PathLike[str], *, task: str | Task) -> OfflineDataset:
    """A d3rlpy MDPDataset file (``dataset.dump(path)``) as an :class:`OfflineDataset`.

    d3rlpy keeps no observation after an episode's last action, so the last observation
    stands in for it; ``terminated`` episodes end ``terminal``, the others ``timeout``.
    """
    src = str(path)
    check_source(DataSource(kind="d3rlpy", ref=src))
    import d3rlpy

    spec = resolve_task(task)
    try:
        buffer = d3rlpy.dataset.ReplayBuffer.load(src, d3rlpy.dataset.InfiniteBuffer())
    except Exception as exc:  # h5py / d3rlpy raise assorted errors for a foreign file
        raise DatasetError(f"{src}: not a d3rlpy MDPDataset file ({type(exc).__name__}: {exc})") from None

    def episodes() -> Iterable[_Episode]:
        for ep in buffer.episodes:
            obs = _flat(spec, ep.observations)
            yield _Episode(
                obs=np.concatenate([obs, obs[-1:]]),
                actions=np.asarray(ep.actions),
                rewards=np.asarray(ep.rewards),
                terminated=bool(ep.terminated),
            )

    extra = {"source": {"d3rlpy": src}, "final_observation": "last"}
    return _assemble(episodes(), task=spec, label="d3rlpy", family="d3rlpy", extra=extra, source=src)


def import_source(source: DataSource, *, task: str | Task | None) -> OfflineDataset:
    if source.kind == "minari":
        return import_minari(source.ref, task=task)
    if task is None:
        raise DatasetError(f"{source.ref}: a d3rlpy file names no env; give the task (--task / task:)")
    return import_d3rlpy(source.ref, task=task)


def import_to_file(
    source: DataSource, out: str | os.PathLike[str], *, task: str | Task | None = None
) -> tuple[OfflineDataset, bool]:
    """Convert ``source`` once and cache it at ``out``; returns (dataset, whether it was converted now).

    A file already at ``out`` that was imported from the same source is reused; one from
    another source is refused (nothing is overwritten).
    """
    p = Path(out)
    if p.exists():
        ds = load_dataset(p)
        if ds.metadata.extra.get("source") != source.to_dict():
            raise DatasetError(
                f"{p}: already holds a dataset from {ds.metadata.extra.get('source') or 'autorl collect'}, "
                f"not {source}; choose another path"
            )
        return ds, False
    ds = import_source(source, task=task)
    p.parent.mkdir(parents=True, exist_ok=True)
    save_dataset(ds, p)
    return ds, True
