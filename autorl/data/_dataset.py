"""Offline datasets: the in-memory arrays, their metadata, fingerprint, validation and HDF5 I/O.

On disk a dataset is one HDF5 file in the flat-array layout that
``d3rlpy.dataset.io.load_v1`` reads (``observations``, ``actions``, ``rewards``, ``terminals``,
``episode_terminals``), so d3rlpy loads it directly, plus what d3rlpy ignores and we need:

* ``timeouts`` (kept explicitly so "terminal and timeout both set" can be detected);
* ``autorl/final_observations``: the state *after* each episode's last action
  (s_{T_i} of Algorithm 1, line 8), which the flat layout cannot hold;
* ``autorl/episode_behaviour``: per-episode index into ``metadata.behaviours``;
* file attributes ``autorl_metadata`` (canonical JSON) and ``autorl_fingerprint``.

The per-episode flat layout is used instead of d3rlpy's own dump format because the latter
writes one group per episode, which is slow at the paper's 100k–500k episodes.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from autorl._fs import atomic_path, canonical_json
from autorl.data._tasks import FetchTask, Task, resolve_task
from autorl.errors import DatasetError

__all__ = [
    "FORMAT_VERSION",
    "DatasetMetadata",
    "DatasetSummary",
    "OfflineDataset",
    "load_dataset",
    "save_dataset",
    "summarize_dataset",
]

FORMAT_VERSION = 1
"""Version of the on-disk layout; bumped when the file layout changes."""

FloatArray = npt.NDArray[np.float32]


class MetadataError(ValueError):
    """A metadata field has the wrong shape; the message starts with its name (``metadata.layout: …``)."""


def _layout_from(value: Any) -> dict[str, list[int]]:
    if not isinstance(value, dict):
        raise MetadataError(
            "metadata.layout: must be a mapping of observation, achieved_goal, desired_goal to [start, stop], "
            f"got {value!r}"
        )
    out: dict[str, list[int]] = {}
    for name, pair in value.items():
        if not (
            isinstance(pair, (list, tuple))
            and len(pair) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) for x in pair)
        ):
            raise MetadataError(f"metadata.layout.{name}: must be [start, stop] (two integers), got {pair!r}")
        out[str(name)] = [int(pair[0]), int(pair[1])]
    return out


@dataclass(frozen=True, kw_only=True)
class DatasetMetadata:
    """What a dataset is: kept in the file, hashed into the fingerprint."""

    task: str
    """Short task name from the task table (``FetchReachDense``)."""
    env_id: str
    """Gymnasium id the data was collected on."""
    layout: dict[str, list[int]]
    """Slices of ``observation``/``achieved_goal``/``desired_goal`` in the flat state."""
    behaviours: tuple[str, ...]
    """Behaviour labels; ``episode_behaviour`` indexes into this tuple."""
    behaviour_policy: str
    """Behaviour family (``scripted``, ``ddpg-her``, ``distilled``, ``synthetic``)."""
    seed: int
    """Seed the data was generated with."""
    generator: str
    """``autorl <version>`` (or another producer) that wrote the data."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form provenance (e.g. the distillation parameters and the source fingerprint)."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": FORMAT_VERSION,
            "task": self.task,
            "env_id": self.env_id,
            "layout": self.layout,
            "behaviours": list(self.behaviours),
            "behaviour_policy": self.behaviour_policy,
            "seed": self.seed,
            "generator": self.generator,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DatasetMetadata:
        """The metadata of a file; a malformed ``layout`` or ``behaviours`` raises :class:`MetadataError`."""
        behaviours = data["behaviours"]
        if not isinstance(behaviours, (list, tuple)) or not all(isinstance(b, str) for b in behaviours):
            raise MetadataError(f"metadata.behaviours: must be a list of labels, got {behaviours!r}")
        return cls(
            task=str(data["task"]),
            env_id=str(data["env_id"]),
            layout=_layout_from(data["layout"]),
            behaviours=tuple(behaviours),
            behaviour_policy=str(data["behaviour_policy"]),
            seed=int(data["seed"]),
            generator=str(data["generator"]),
            extra=dict(data.get("extra", {})),
        )


@dataclass(frozen=True, eq=False)
class OfflineDataset:
    """A Fetch offline dataset as flat arrays with episode boundaries.

    Transition ``t`` is (observations[t], actions[t], rewards[t]); an episode ends at ``t``
    when ``terminals[t]`` (success) or ``timeouts[t]`` (step limit), never both.
    """

    observations: FloatArray
    actions: FloatArray
    rewards: FloatArray
    terminals: FloatArray
    timeouts: FloatArray
    final_observations: FloatArray
    episode_behaviour: npt.NDArray[np.int16]
    metadata: DatasetMetadata

    # -- structure -------------------------------------------------------------------------
    @property
    def n_transitions(self) -> int:
        return int(self.observations.shape[0])

    @property
    def episode_ends(self) -> npt.NDArray[np.int64]:
        """Index one past the last transition of each episode."""
        return np.flatnonzero((self.terminals > 0) | (self.timeouts > 0)).astype(np.int64) + 1

    @property
    def episode_starts(self) -> npt.NDArray[np.int64]:
        ends = self.episode_ends
        return np.concatenate([[0], ends[:-1]]).astype(np.int64)

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def episode_lengths(self) -> npt.NDArray[np.int64]:
        return self.episode_ends - self.episode_starts

    @property
    def episode_returns(self) -> npt.NDArray[np.float64]:
        """Undiscounted return per episode."""
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts)

    @property
    def has_success(self) -> bool:
        """Whether episodes can succeed: Fetch, or another task whose layout has goal slices."""
        return isinstance(self.task, FetchTask) or {"achieved_goal", "desired_goal"} <= set(self.metadata.layout)

    @property
    def episode_success(self) -> npt.NDArray[np.bool_]:
        """Whether each episode succeeded.

        Fetch: it ended ``terminal`` (the success rule). Other goal-conditioned tasks: the final
        achieved goal lies within the task's threshold of the desired one. No goals: all false.
        """
        task = self.task
        if isinstance(task, FetchTask):
            return self.terminals[self.episode_ends - 1] > 0
        if not self.has_success:
            return np.zeros(self.n_episodes, dtype=np.bool_)
        (a0, a1), (d0, d1) = self.metadata.layout["achieved_goal"], self.metadata.layout["desired_goal"]
        fo = self.final_observations
        near: npt.NDArray[np.bool_] = np.linalg.norm(fo[:, a0:a1] - fo[:, d0:d1], axis=1) <= task.success_threshold
        return near

    @property
    def task(self) -> Task:
        return resolve_task(self.metadata.task)

    # -- identity --------------------------------------------------------------------------
    def fingerprint(self) -> str:
        """sha256 over every array (name, dtype, shape, bytes) and the canonical metadata."""
        h = hashlib.sha256()
        for name, arr in self._arrays().items():
            a = np.ascontiguousarray(arr)
            h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
            h.update(a.data)  # the buffer itself, no copy (16M-transition datasets are GBs)
        h.update(canonical_json(self.metadata.to_dict()).encode())
        return h.hexdigest()

    def _arrays(self) -> dict[str, np.ndarray[Any, Any]]:
        return {
            "observations": self.observations,
            "actions": self.actions,
            "rewards": self.rewards,
            "terminals": self.terminals,
            "timeouts": self.timeouts,
            "final_observations": self.final_observations,
            "episode_behaviour": self.episode_behaviour,
        }

    # -- transforms ------------------------------------------------------------------------
    def select_episodes(self, indices: npt.ArrayLike, *, metadata: DatasetMetadata | None = None) -> OfflineDataset:
        """A new dataset holding the given episodes, in the given order, byte-identical."""
        idx = np.asarray(indices, dtype=np.int64)
        starts, ends = self.episode_starts, self.episode_ends
        if idx.size:
            rows = np.concatenate([np.arange(starts[i], ends[i]) for i in idx])
        else:
            rows = np.zeros(0, dtype=np.int64)
        return OfflineDataset(
            observations=self.observations[rows],
            actions=self.actions[rows],
            rewards=self.rewards[rows],
            terminals=self.terminals[rows],
            timeouts=self.timeouts[rows],
            final_observations=self.final_observations[idx],
            episode_behaviour=self.episode_behaviour[idx],
            metadata=metadata or self.metadata,
        )

    def with_metadata(self, **changes: Any) -> OfflineDataset:
        return replace(self, metadata=replace(self.metadata, **changes))

    def to_d3rlpy(self) -> Any:
        """The data as a ``d3rlpy.dataset.MDPDataset`` (continuous actions)."""
        import d3rlpy

        return d3rlpy.dataset.MDPDataset(
            observations=self.observations,
            actions=self.actions,
            rewards=self.rewards,
            terminals=self.terminals,
            timeouts=self.timeouts,
            action_space=d3rlpy.ActionSpace.CONTINUOUS,
        )

    # -- checks ----------------------------------------------------------------------------
    def validate(self, *, source: str = "<memory>") -> None:
        """Raise :class:`DatasetError` naming ``source`` on the first inconsistency found."""

        def fail(problem: str) -> None:
            raise DatasetError(f"{source}: {problem}")

        try:
            task = resolve_task(self.metadata.task)
        except DatasetError as exc:
            fail(str(exc))
            raise  # unreachable; keeps type checkers happy
        n = self.observations.shape[0]
        if n == 0:
            fail("dataset is empty (0 transitions); collect some episodes first")
        for name in ("actions", "rewards", "terminals", "timeouts"):
            m = getattr(self, name).shape[0]
            if m != n:
                fail(f"array lengths differ: observations has {n} rows but {name} has {m}")
        if self.observations.ndim != 2 or self.observations.shape[1] != task.state_size:
            width = self.observations.shape[1] if self.observations.ndim == 2 else self.observations.shape[1:]
            fail(
                f"observation width {width} does not match task {task.name} (its env observes "
                f"{task.state_size} values); is this dataset for another task?"
            )
        if self.actions.ndim != 2 or self.actions.shape[1] != task.action_size:
            fail(f"action width {self.actions.shape[1:]} does not match task {task.name} (expected {task.action_size})")
        expected = task.layout_dict()
        layout = self.metadata.layout
        if set(layout) != set(expected):
            fail(f"metadata.layout: must have the keys {', '.join(expected)}, got {', '.join(layout) or 'none'}")
        if {k: list(v) for k, v in layout.items()} != expected:
            fail(f"metadata.layout: must be {expected} for {task.name}, got {layout}")
        for name in ("observations", "actions", "rewards", "final_observations"):
            arr = getattr(self, name)
            if not np.all(np.isfinite(arr)):
                bad = int(np.flatnonzero(~np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1))[0])
                fail(f"{name} contains NaN or inf (first at row {bad})")
        both = np.flatnonzero((self.terminals > 0) & (self.timeouts > 0))
        if both.size:
            fail(f"terminal and timeout both set at transition {int(both[0])}; an episode ends one way")
        if not (self.terminals[-1] > 0 or self.timeouts[-1] > 0):
            fail("last transition ends no episode (neither terminal nor timeout is set)")
        e = self.n_episodes
        if self.final_observations.shape != (e, task.state_size):
            fail(f"final_observations has shape {self.final_observations.shape}, expected ({e}, {task.state_size})")
        if self.episode_behaviour.shape != (e,):
            fail(f"episode_behaviour has shape {self.episode_behaviour.shape}, expected ({e},)")
        wrong = _bad_behaviour(self.episode_behaviour, len(self.metadata.behaviours))
        if wrong is not None:
            fail(wrong)


# -- I/O -------------------------------------------------------------------------------------
def save_dataset(dataset: OfflineDataset, path: str | os.PathLike[str]) -> str:
    """Validate and write ``dataset`` to ``path`` atomically; returns its fingerprint."""
    import h5py

    dataset.validate(source=str(path))
    fingerprint = dataset.fingerprint()
    with atomic_path(path, suffix=".h5") as tmp, h5py.File(tmp, "w") as h5:
        h5.create_dataset("observations", data=dataset.observations)
        h5.create_dataset("actions", data=dataset.actions)
        h5.create_dataset("rewards", data=dataset.rewards)
        h5.create_dataset("terminals", data=dataset.terminals)
        h5.create_dataset("timeouts", data=dataset.timeouts)
        episode_terminals = ((dataset.terminals > 0) | (dataset.timeouts > 0)).astype(np.float32)
        h5.create_dataset("episode_terminals", data=episode_terminals)
        h5.create_dataset("autorl/final_observations", data=dataset.final_observations)
        h5.create_dataset("autorl/episode_behaviour", data=dataset.episode_behaviour)
        h5.attrs["autorl_metadata"] = canonical_json(dataset.metadata.to_dict())
        h5.attrs["autorl_fingerprint"] = fingerprint
        h5.attrs["autorl_format_version"] = FORMAT_VERSION
    return fingerprint


_REQUIRED = ("observations", "actions", "rewards", "terminals", "timeouts")
_PER_EPISODE = ("autorl/final_observations", "autorl/episode_behaviour")


def _bad_behaviour(values: np.ndarray[Any, Any], n_labels: int) -> str | None:
    """Why ``values`` are not episode indices into ``n_labels`` behaviour labels (None: they are)."""
    if values.size == 0:
        return None
    bad = np.flatnonzero((values < 0) | (values >= n_labels))
    if not bad.size:
        return None
    i = int(bad[0])
    return (
        f"autorl/episode_behaviour: must index metadata.behaviours (0..{n_labels - 1}), "
        f"got {int(values[i])} at episode {i}"
    )


def _read_array(h5: Any, name: str, src: str, *, per: str) -> np.ndarray[Any, Any]:
    """The values of HDF5 dataset ``name``, refusing groups, scalars and non-numeric dtypes by name."""
    import h5py

    obj = h5.get(name)
    if obj is None:
        raise DatasetError(f"{src}: {name}: missing; was it written by autorl collect?")
    if not isinstance(obj, h5py.Dataset):
        kind = "an HDF5 group" if isinstance(obj, h5py.Group) else f"a {type(obj).__name__}"
        raise DatasetError(f"{src}: {name}: must be an array, found {kind}")
    if obj.shape is None or len(obj.shape) == 0:
        raise DatasetError(f"{src}: {name}: must be an array with one entry per {per}, got a 0-d (scalar) value")
    if obj.dtype.kind not in "biuf":
        raise DatasetError(f"{src}: {name}: must hold numbers, got dtype {obj.dtype}")
    return np.asarray(obj[()])


def load_dataset(path: str | os.PathLike[str], *, verify_fingerprint: bool = True) -> OfflineDataset:
    """Read and validate a dataset written by :func:`save_dataset`.

    Raises:
        DatasetError: the file is missing, not HDF5, truncated, lacks arrays or metadata, holds
            a group, a scalar or non-numeric values where an array belongs, has a malformed
            metadata field, is internally inconsistent, or its content no longer matches its
            fingerprint. The message names the file and the field.
    """
    import h5py

    src = str(path)
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{src}: no such dataset file")
    try:
        h5 = h5py.File(p, "r")
    except OSError as exc:
        raise DatasetError(f"{src}: not a readable HDF5 file (truncated or wrong format): {exc}") from None
    try:
        with h5:
            missing = [k for k in _REQUIRED if k not in h5]
            if missing:
                raise DatasetError(f"{src}: missing array(s) {', '.join(missing)}; was it written by autorl collect?")
            if "autorl_metadata" not in h5.attrs:
                raise DatasetError(f"{src}: no autorl_metadata attribute; was it written by autorl collect?")
            try:
                meta = DatasetMetadata.from_dict(json.loads(str(h5.attrs["autorl_metadata"])))
            except MetadataError as exc:
                raise DatasetError(f"{src}: {exc}") from None
            except KeyError as exc:
                raise DatasetError(f"{src}: autorl_metadata lacks {exc.args[0]!r}") from None
            except (ValueError, TypeError, AttributeError) as exc:
                raise DatasetError(f"{src}: unreadable autorl_metadata ({exc})") from None
            stored_fp = str(h5.attrs.get("autorl_fingerprint", ""))
            arrays = {k: _read_array(h5, k, src, per="transition") for k in _REQUIRED}
            final, behaviour = (_read_array(h5, k, src, per="episode") for k in _PER_EPISODE)
    except OSError as exc:
        raise DatasetError(f"{src}: HDF5 read failed (truncated file?): {exc}") from None
    if behaviour.dtype.kind not in "iu":
        raise DatasetError(f"{src}: autorl/episode_behaviour: must hold integers, got dtype {behaviour.dtype}")
    bad = _bad_behaviour(behaviour.reshape(-1), len(meta.behaviours))  # before the int16 cast can wrap a value
    if bad is not None:
        raise DatasetError(f"{src}: {bad}")
    ds = OfflineDataset(
        observations=np.asarray(arrays["observations"], dtype=np.float32),
        actions=np.asarray(arrays["actions"], dtype=np.float32),
        rewards=np.asarray(arrays["rewards"], dtype=np.float32).reshape(-1),
        terminals=np.asarray(arrays["terminals"], dtype=np.float32).reshape(-1),
        timeouts=np.asarray(arrays["timeouts"], dtype=np.float32).reshape(-1),
        final_observations=np.asarray(final, dtype=np.float32),
        episode_behaviour=np.asarray(behaviour, dtype=np.int16),
        metadata=meta,
    )
    ds.validate(source=src)
    if verify_fingerprint and stored_fp and ds.fingerprint() != stored_fp:
        raise DatasetError(f"{src}: content does not match its stored fingerprint (file modified or corrupt)")
    return ds


@dataclass(frozen=True, kw_only=True)
class DatasetSummary:
    """What ``autorl dataset info`` prints."""

    path: str
    task: str
    episodes: int
    transitions: int
    success_rate: float | None
    """``None`` where the task has no success (no goals: Algorithm 1's success term is off)."""
    return_mean: float
    return_min: float
    return_max: float
    fingerprint: str
    behaviour_policy: str
    behaviour_mix: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def summarize_dataset(dataset: OfflineDataset, *, path: str = "<memory>") -> DatasetSummary:
    """Episode/transition counts, success rate, return statistics, fingerprint, behaviour mix."""
    returns = dataset.episode_returns
    counts = np.bincount(dataset.episode_behaviour, minlength=len(dataset.metadata.behaviours))
    return DatasetSummary(
        path=path,
        task=dataset.metadata.task,
        episodes=dataset.n_episodes,
        transitions=dataset.n_transitions,
        success_rate=float(dataset.episode_success.mean()) if dataset.has_success else None,
        return_mean=float(returns.mean()),
        return_min=float(returns.min()),
        return_max=float(returns.max()),
        fingerprint=dataset.fingerprint(),
        behaviour_policy=dataset.metadata.behaviour_policy,
        behaviour_mix={b: int(c) for b, c in zip(dataset.metadata.behaviours, counts, strict=True)},
    )
