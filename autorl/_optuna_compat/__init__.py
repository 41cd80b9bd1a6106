"""The only module of autorl that touches Optuna's private names (checked against Optuna 4.9.0).

Optuna has no public API for a few things autorl needs: a study's storage and id, a trial's
id, the ``RDBStorage`` behind the ``_CachedStorage`` that ``create_study``/``load_study`` wrap
it in, the heartbeat rows, the artifact-attribute prefix and the ``ArtifactStore`` protocol.
Each is wrapped here once, by a small typed function whose docstring names the private name
and the Optuna version it was checked against, and ``tests/test_optuna_compat.py`` has one
test per name, so an Optuna upgrade that moves one breaks exactly one test, not a study.

The Optuna storage autorl opens lives here too (:mod:`autorl._optuna_compat._storage`):
:func:`open_optuna_storage` returns a ``RetryingRDBStorage``, which overrides the private
``RDBStorage`` methods that ``_CachedStorage`` calls on its backend (``_create_new_trial``,
``_get_trials``, ``_set_trial_param``, ``_get_best_trial_id``, ``_get_stale_trial_ids``) so that
they retry database blips; ``tests/test_optuna_compat.py`` checks that ``_CachedStorage`` still
reaches each of them, and ``tests/test_layout.py`` that no class outside this package overrides
an underscore method of an Optuna class.

Optuna's gRPC storage proxy is opened and served here too (:mod:`autorl._optuna_compat._proxy`).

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
``trial_heartbeats``        ``optuna.storages._rdb.models.TrialHeartbeatModel`` (table
                            ``trial_heartbeats``)
``filesystem_store_root``   ``FileSystemArtifactStore._base_path``
``cache_alembic_scripts``   ``optuna.storages._rdb.storage._VersionManager._create_alembic_script``
``write_finished_trial_attr`` ``optuna.storages._rdb.models.Trial{User,System}AttributeModel``,
                            ``_CachedStorage._studies`` (a finished trial's attr, upserted)
``remove_system_attr``      ``optuna.storages._rdb.models.{Trial,Study}SystemAttributeModel``,
                            ``_CachedStorage._studies`` (a trial's or study's system attr, deleted)
``serve_storage_proxy``     ``optuna.storages._grpc.server.make_server`` (the public
                            ``run_grpc_proxy_server`` without its blocking wait)
==========================  ==================================================================
"""

from __future__ import annotations

import contextlib
import datetime
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa

from autorl._optuna_compat._proxy import (
    GRPC_HINT,
    open_proxy_storage,
    parse_proxy_address,
    serve_storage_proxy,
    start_storage_proxy,
)
from autorl._optuna_compat._storage import CREATE_TOKEN_ATTR, open_optuna_storage

if TYPE_CHECKING:  # Optuna is imported on first use: `import autorl.latent` stays light
    import optuna
    from optuna.artifacts._protocol import ArtifactStore as ArtifactStore
    from optuna.study._frozen import FrozenStudy  # not exported publicly (Optuna 4.9.0)

    from autorl._optuna_compat._storage import RetryingRDBStorage as RetryingRDBStorage

    ARTIFACTS_ATTR_PREFIX: str

__all__ = [
    "ARTIFACTS_ATTR_PREFIX",
    "CHECKED_OPTUNA_VERSION",
    "CREATE_TOKEN_ATTR",
    "GRPC_HINT",
    "ArtifactStore",
    "RetryingRDBStorage",
    "cache_alembic_scripts",
    "filesystem_store_root",
    "open_optuna_storage",
    "open_proxy_storage",
    "parse_proxy_address",
    "rdb_engine",
    "rdb_storage",
    "remove_system_attr",
    "serve_storage_proxy",
    "start_storage_proxy",
    "study_id",
    "study_storage",
    "trial_heartbeats",
    "trial_id",
    "write_finished_trial_attr",
]

CHECKED_OPTUNA_VERSION = "4.9.0"
"""The Optuna release every wrapper here was read against."""


def __getattr__(name: str) -> Any:
    """``ArtifactStore`` (``optuna.artifacts._protocol.ArtifactStore``), ``ARTIFACTS_ATTR_PREFIX``
    (``optuna.artifacts._upload.ARTIFACTS_ATTR_PREFIX``) and ``RetryingRDBStorage``, imported on
    first use; Optuna 4.9.0."""
    if name == "ArtifactStore":
        from optuna.artifacts._protocol import ArtifactStore

        return ArtifactStore
    if name == "ARTIFACTS_ATTR_PREFIX":
        from optuna.artifacts._upload import ARTIFACTS_ATTR_PREFIX

        return ARTIFACTS_ATTR_PREFIX
    if name == "RetryingRDBStorage":  # defined on first use: Optuna is imported lazily
        from autorl._optuna_compat import _storage

        return _storage.RetryingRDBStorage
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


def trial_heartbeats(storage: optuna.Study | optuna.storages.BaseStorage) -> dict[int, datetime.datetime]:
    """Trial id → its last heartbeat, in the database's clock, for the trials that have a heartbeat row
    (``optuna.storages._rdb.models.TrialHeartbeatModel``, table ``trial_heartbeats``; Optuna 4.9.0 has
    no public API for it); for a study, only its trials."""
    import optuna
    from optuna.storages._rdb.models import TrialHeartbeatModel, TrialModel

    stmt = sa.select(TrialHeartbeatModel.trial_id, TrialHeartbeatModel.heartbeat)
    if isinstance(storage, optuna.Study):
        stmt = stmt.join(TrialModel, TrialModel.trial_id == TrialHeartbeatModel.trial_id).where(
            TrialModel.study_id == study_id(storage)
        )
    with rdb_engine(storage).connect() as conn:
        return {int(row[0]): row[1] for row in conn.execute(stmt)}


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


def write_finished_trial_attr(
    study: optuna.Study,
    trial: optuna.trial.FrozenTrial | optuna.trial.Trial | int,
    key: str,
    value: Any,
    *,
    system: bool = False,
) -> None:
    """Set a user attr (``system=True``: a system attr) of a trial even when it has finished.

    Optuna refuses attrs on a finished trial (``RDBStorage.check_trial_is_updatable``), but a
    study's outputs (test scores, a removed policy) are known only later. This upserts the row
    by ``(trial_id, key)`` in ``optuna.storages._rdb.models.TrialUserAttributeModel`` (table
    ``trial_user_attributes``; ``TrialSystemAttributeModel``, ``trial_system_attributes``, with
    ``system``), the value stored as ``json.dumps(value)`` as ``RDBStorage`` stores it, so
    ``trial.user_attrs[key] == value`` for every reader. Then the study's ``_CachedStorage``
    re-reads the trial on its next ``get_trials`` (the id goes into
    ``_StudyInfo.unfinished_trial_ids``); other processes' caches keep the old value until they
    load the study afresh. Optuna 4.9.0.

    Args:
        study: the trial's study (RDB storage).
        trial: a trial of it, or its storage id (:func:`trial_id`).
        key: the attribute name.
        value: any JSON-serialisable value.
        system: write a system attr (e.g. ``artifacts:<id>``) instead of a user attr.

    Raises:
        TypeError: the study is not on an ``RDBStorage``, or ``value`` is not JSON-serialisable.
        KeyError: no trial with that id in this study.
    """
    import json

    from optuna.storages._rdb.models import TrialModel, TrialSystemAttributeModel, TrialUserAttributeModel

    tid = trial if isinstance(trial, int) else trial_id(trial)
    text = json.dumps(value)
    table = (TrialSystemAttributeModel if system else TrialUserAttributeModel).__table__
    where = (table.c.trial_id == tid) & (table.c.key == key)
    engine = rdb_engine(study)
    for attempt in (1, 2):
        try:
            with engine.begin() as conn:
                owner = conn.execute(sa.select(TrialModel.study_id).where(TrialModel.trial_id == tid)).scalar()
                if owner is None or int(owner) != study_id(study):
                    raise KeyError(f"no trial with id {tid} in study {study.study_name!r}")
                if conn.execute(sa.update(table).where(where).values(value_json=text)).rowcount == 0:
                    conn.execute(sa.insert(table).values(trial_id=tid, key=key, value_json=text))
            break
        except sa.exc.IntegrityError:  # a concurrent writer inserted the row first: update it (once)
            if attempt == 2:
                raise
    _reread_trial(study, tid)


def _reread_trial(study: optuna.Study, tid: int) -> None:
    """Make the study's ``_CachedStorage`` re-read trial ``tid`` on its next ``get_trials`` (the id
    goes into ``_StudyInfo.unfinished_trial_ids``; Optuna 4.9.0)."""
    from optuna.storages._cached_storage import _CachedStorage

    cached = study_storage(study)
    if isinstance(cached, _CachedStorage):
        with cached._lock:
            info = cached._studies.get(study_id(study))
            if info is not None:
                info.unfinished_trial_ids.add(tid)


def remove_system_attr(
    study: optuna.Study, key: str, *, trial: optuna.trial.FrozenTrial | optuna.trial.Trial | int | None = None
) -> bool:
    """Delete a system attr of a trial (any state) or, with ``trial=None``, of the study itself.

    Optuna has no delete for attrs; optuna-dashboard "deletes" an artifact by setting its
    ``artifacts:<id>`` attr to ``null``, which Optuna's own ``get_all_artifact_meta`` then fails on
    (``TypeError: 'NoneType' object is not subscriptable``). Removing the row leaves both APIs
    listing exactly the artifacts that exist. Deletes from
    ``optuna.storages._rdb.models.TrialSystemAttributeModel`` (table ``trial_system_attributes``) or
    ``StudySystemAttributeModel`` (``study_system_attributes``) and makes the study's
    ``_CachedStorage`` re-read the trial; Optuna 4.9.0.

    Returns:
        Whether a row was deleted (False: there was none).

    Raises:
        TypeError: the study is not on an ``RDBStorage``.
        KeyError: no trial with that id in this study.
    """
    from optuna.storages._rdb.models import StudySystemAttributeModel, TrialModel, TrialSystemAttributeModel

    sid = study_id(study)
    with rdb_engine(study).begin() as conn:
        if trial is None:
            table = StudySystemAttributeModel.__table__
            deleted = conn.execute(sa.delete(table).where((table.c.study_id == sid) & (table.c.key == key))).rowcount
            return bool(deleted)
        tid = trial if isinstance(trial, int) else trial_id(trial)
        owner = conn.execute(sa.select(TrialModel.study_id).where(TrialModel.trial_id == tid)).scalar()
        if owner is None or int(owner) != sid:
            raise KeyError(f"no trial with id {tid} in study {study.study_name!r}")
        table = TrialSystemAttributeModel.__table__
        deleted = conn.execute(sa.delete(table).where((table.c.trial_id == tid) & (table.c.key == key))).rowcount
    _reread_trial(study, tid)
    return bool(deleted)
