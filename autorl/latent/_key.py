"""Content-addressed CVAE keys (DESIGN.md §3, "CVAE artifact").

Key = sha256 of the canonical JSON of every input that changes the weights: the source data
(distilled-subset key, or the dataset fingerprint when not distilled), the task, the CVAE
architecture, and the training settings of :meth:`CVAEConfig.key_fields` (δ, W, P, max or
fixed steps, optimiser, learning rate, batch size, β, seed), plus a schema version that is
bumped whenever training code changes what a given key would produce.
"""

from __future__ import annotations

import re
import weakref
from typing import Any

from autorl._fs import sha256_json
from autorl.data import OfflineDataset, resolve_task
from autorl.errors import RegistryError
from autorl.latent._artifact import CVAEArchitecture
from autorl.latent._config import CVAEConfig

__all__ = [
    "KEY_SCHEMA_VERSION",
    "architecture_for",
    "cvae_key",
    "dataset_fingerprint",
    "key_document",
    "validate_key",
]

KEY_SCHEMA_VERSION = 1
"""Bumped when the training code changes the weights a given set of inputs produces."""

_KEY_RE = re.compile(r"^[0-9a-f]{64}$")
_SOURCE_RE = re.compile(r"^[0-9A-Za-z_.:-]{1,200}$")


_FINGERPRINTS: weakref.WeakKeyDictionary[OfflineDataset, str] = weakref.WeakKeyDictionary()


def dataset_fingerprint(dataset: OfflineDataset) -> str:
    """``dataset.fingerprint()``, computed once per dataset object (datasets are treated as
    immutable; hashing a paper-sized dataset takes a noticeable fraction of a second)."""
    fp = _FINGERPRINTS.get(dataset)
    if fp is None:
        fp = dataset.fingerprint()
        _FINGERPRINTS[dataset] = fp
    return fp


def validate_key(key: object) -> str:
    """Return ``key`` if it is 64 lowercase hex characters, else raise :class:`RegistryError`.

    Keys become storage names, so anything else (``../``, slashes, upper case) is refused.
    """
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise RegistryError(f"invalid CVAE key {key!r}: expected 64 lowercase hex characters (a sha256)")
    return key


def architecture_for(config: CVAEConfig, *, observation_size: int, action_size: int) -> CVAEArchitecture:
    """The architecture d3rlpy's PLAS builds for these sizes (latent = 2 × action size)."""
    return CVAEArchitecture(
        observation_size=int(observation_size),
        action_size=int(action_size),
        latent_size=2 * int(action_size),
        hidden_units=tuple(config.hidden_units),
        activation=config.activation,
    )


def _source_of(dataset_or_fingerprint: OfflineDataset | str, task: str | None) -> tuple[str, str, int, int]:
    """(source key, task name, observation size, action size)."""
    if isinstance(dataset_or_fingerprint, OfflineDataset):
        ds = dataset_or_fingerprint
        name = resolve_task(task or ds.metadata.task).name
        return dataset_fingerprint(ds), name, int(ds.observations.shape[1]), int(ds.actions.shape[1])
    source = dataset_or_fingerprint
    if not isinstance(source, str) or not _SOURCE_RE.match(source):
        raise RegistryError(
            f"invalid source key {source!r}: expected a dataset fingerprint or distilled-subset key "
            "([0-9A-Za-z_.:-], at most 200 characters)"
        )
    if task is None:
        raise RegistryError("cvae_key: task= is required when the source is a fingerprint or subset key")
    spec = resolve_task(task)
    return source, spec.name, spec.state_size, spec.action_size


def key_document(
    config: CVAEConfig,
    dataset_or_fingerprint: OfflineDataset | str,
    *,
    task: str | None = None,
    source_key: str | None = None,
) -> dict[str, Any]:
    """The JSON document whose sha256 is the key (kept in the registry row for inspection)."""
    source, task_name, obs_size, act_size = _source_of(dataset_or_fingerprint, task)
    if source_key is not None:
        source = _source_of(source_key, task_name)[0]
    arch = architecture_for(config, observation_size=obs_size, action_size=act_size)
    return {
        "schema": KEY_SCHEMA_VERSION,
        "source": source,
        "task": task_name,
        "architecture": arch.to_dict(),
        "training": config.key_fields(),
    }


def cvae_key(
    config: CVAEConfig,
    dataset_or_fingerprint: OfflineDataset | str,
    *,
    task: str | None = None,
    source_key: str | None = None,
) -> str:
    """The registry key of the CVAE ``config`` trains on this data.

    Args:
        config: The pre-training settings.
        dataset_or_fingerprint: The training data, or its fingerprint / distilled-subset key
            (then ``task`` is required and the sizes come from the task table).
        task: Task name; defaults to the dataset's.
        source_key: Identify the data by this key instead of the dataset's fingerprint (pass
            the distilled-subset key when the dataset came out of ``autorl.distill``).

    Example:
        >>> from autorl.data import make_synthetic_dataset
        >>> ds = make_synthetic_dataset(n_episodes=2)
        >>> key = cvae_key(CVAEConfig(seed=3), ds)
        >>> len(key), key == cvae_key(CVAEConfig(seed=3), ds.fingerprint(), task="FetchReachDense")
        (64, True)
    """
    return sha256_json(key_document(config, dataset_or_fingerprint, task=task, source_key=source_key))
