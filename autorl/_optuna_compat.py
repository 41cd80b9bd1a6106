"""The only module of autorl that touches Optuna's private names (checked against Optuna 4.9.0).

Optuna has no public API for a few things autorl needs: a study's storage and id, a trial's
id, the ``RDBStorage`` behind the ``_CachedStorage`` that ``create_study``/``load_study`` wrap
it in, the heartbeat rows, the artifact-attribute prefix and the ``ArtifactStore`` protocol.
Each is wrapped here once, by a small typed function whose docstring names the private name
and the Optuna version it was checked against, and ``tests/test_optuna_compat.py`` has one
test per name, so an Optuna upgrade that moves one breaks exactly one test, not a study.

Optuna and its private modules are imported inside the functions (and :data:`ArtifactStore` /
:data:`ARTIFACTS_ATTR_PREFIX` on first use), so a moved name breaks only what uses it.

==========================  ==================================================================
``ArtifactStore``           ``optuna.artifacts._protocol.ArtifactStore`` (the protocol type)
``ARTIFACTS_ATTR_PREFIX``   ``optuna.artifacts._upload.ARTIFACTS_ATTR_PREFIX`` (``"artifacts:"``)
``study_storage``           ``Study._storage``
``study_id``                ``Study._study_id`` / ``FrozenStudy._study_id``
``trial_id``                ``Trial._trial_id`` / ``FrozenTrial._trial_id``
``rdb_storage``             ``optuna.storages._CachedStorage._backend``
``rdb_engine``              ``RDBStorage.engine`` (undocumented attribute)
``heartbeat_trial_ids``     ``optuna.storages._rdb.models.TrialHeartbeatModel`` (table
                            ``trial_heartbeats``)
``filesystem_store_root``   ``FileSystemArtifactStore._base_path``
``cache_alembic_scripts``   ``optuna.storages._rdb.storage._VersionManager._create_alembic_script``
==========================  ==================================================================
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa

if TYPE_CHECKING:  # Optuna is imported on first use: `import autorl.latent` stays light
    import optuna
    from optuna.artifacts._protocol import ArtifactStore as ArtifactStore
    from optuna.study._frozen import FrozenStudy  # not exported publicly (Optuna 4.9.0)

    ARTIFACTS_ATTR_PREFIX: str

__all__ = [
    "ARTIFACTS_ATTR_PREFIX",
    "CHECKED_OPTUNA_VERSION",
    "ArtifactStore",
    "cache_alembic_scripts",
    "filesystem_store_root",
    "heartbeat_trial_ids",
    "rdb_engine",
    "rdb_storage",
    "study_id",
    "study_storage",
    "trial_id",
]

CHECKED_OPTUNA_VERSION = "4.9.0"
"""The Optuna release every wrapper here was read against."""


def __getattr__(name: str) -> Any:
    """``ArtifactStore`` (``optuna.artifacts._protocol.ArtifactStore``) and ``ARTIFACTS_ATTR_PREFIX``
    (``optuna.artifacts._upload.ARTIFACTS_ATTR_PREFIX``), imported on first use; Optuna 4.9.0."""
    if name == "ArtifactStore":
        from optuna.artifacts._protocol import ArtifactStore

        return ArtifactStore
    if name == "ARTIFACTS_ATTR_PREFIX":
        from optuna.artifacts._upload import ARTIFACTS_ATTR_PREFIX

        return ARTIFACTS_ATTR_PREFIX
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def study_storage(study: optuna.Study) -> optuna.storages.BaseStorage:
    """The storage a study reads and writes through (``Study._storage``; Optuna 4.9.0)."""
    storage: optuna.storages.BaseStorage = study._storage
    return storage


def study_id(study: optuna.Study | FrozenStudy) -> int:
    """The storage's id of a study (``Study._study_id`` / ``FrozenStudy._study_id``; Optuna 4.9.0)."""
    return int(study._study_id)


def trial_id(trial: optuna.trial.Trial | optuna.trial.FrozenTrial) -> int:
    """The storage's id of a trial, unique across studies (``Trial._trial_id`` / ``FrozenTrial._trial_id``; Optuna 4.9.0)."""
    return int(trial._trial_id)


def rdb_storage(storage: optuna.Study | optuna.storages.BaseStorage) -> optuna.storages.RDBStorage:
    """The ``RDBStorage`` behind a study or storage, unwrapping ``optuna.storages._CachedStorage._backend``
    (what ``create_study``/``load_study`` wrap every RDB storage in; Optuna 4.9.0).

    Raises:
        TypeError: the study or storage is not backed by an ``RDBStorage`` (in-memory, journal).
    """
    import optuna
    from optuna.storages._cached_storage import _CachedStorage

    obj: Any = study_storage(storage) if isinstance(storage, optuna.Study) else storage
    if isinstance(obj, _CachedStorage):
        obj = obj._backend
    if not isinstance(obj, optuna.storages.RDBStorage):
        raise TypeError(f"expected a study or storage backed by an optuna RDBStorage, got {type(obj).__name__}")
    return obj


def rdb_engine(storage: optuna.Study | optuna.storages.BaseStorage) -> sa.Engine:
    """The SQLAlchemy engine of the ``RDBStorage`` behind a study or storage (``RDBStorage.engine``,
    undocumented; through :func:`rdb_storage`; Optuna 4.9.0)."""
    engine: sa.Engine = rdb_storage(storage).engine
    return engine


def heartbeat_trial_ids(storage: optuna.Study | optuna.storages.BaseStorage) -> set[int]:
    """Ids of the trials that have a heartbeat row (``optuna.storages._rdb.models.TrialHeartbeatModel``,
    table ``trial_heartbeats``; Optuna 4.9.0 has no public API for it); for a study, only its trials."""
    import optuna
    from optuna.storages._rdb.models import TrialHeartbeatModel, TrialModel

    stmt = sa.select(TrialHeartbeatModel.trial_id)
    if isinstance(storage, optuna.Study):
        stmt = stmt.join(TrialModel, TrialModel.trial_id == TrialHeartbeatModel.trial_id).where(
            TrialModel.study_id == study_id(storage)
        )
    with rdb_engine(storage).connect() as conn:
        return {int(row[0]) for row in conn.execute(stmt)}


def filesystem_store_root(store: object) -> Path | None:
    """The directory of a ``FileSystemArtifactStore`` (``FileSystemArtifactStore._base_path``; Optuna 4.9.0),
    None for any other store."""
    from optuna.artifacts import FileSystemArtifactStore

    if not isinstance(store, FileSystemArtifactStore):
        return None
    return Path(store._base_path)


@contextlib.contextmanager
def cache_alembic_scripts() -> Iterator[None]:
    """Speed only (tests): read Optuna's alembic revision files once, not per new ``RDBStorage``
    (patches ``optuna.storages._rdb.storage._VersionManager._create_alembic_script``; Optuna 4.9.0)."""
    from optuna.storages._rdb.storage import _VersionManager

    original = _VersionManager._create_alembic_script
    cache: dict[str, Any] = {}

    def cached(self: Any) -> Any:
        if "script" not in cache:
            cache["script"] = original(self)
        return cache["script"]

    _VersionManager._create_alembic_script = cached  # type: ignore[method-assign]
    try:
        yield
    finally:
        _VersionManager._create_alembic_script = original  # type: ignore[method-assign]
