"""autorl._optuna_compat: one test per private Optuna name it wraps.

An Optuna upgrade that moves or renames one of them fails exactly the test named after it
(and the fix is in ``autorl/_optuna_compat.py`` alone), instead of failing a study.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import optuna
import pytest
import sqlalchemy as sa

from autorl import _optuna_compat as compat
from autorl._db import HeartbeatSettings, open_optuna_storage
from autorl.latent import InMemoryArtifactStore


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path}/compat.db"


def test_checked_version_is_the_installed_major() -> None:
    assert compat.CHECKED_OPTUNA_VERSION.split(".")[0] == optuna.__version__.split(".")[0]


def test_artifact_store_protocol() -> None:
    """``optuna.artifacts._protocol.ArtifactStore``."""
    from autorl._optuna_compat import ArtifactStore

    assert {"open_reader", "write", "remove"} <= set(dir(ArtifactStore))
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        compat.Nope  # noqa: B018


def test_artifacts_attr_prefix_names_uploaded_artifacts(url: str, tmp_path: Path) -> None:
    """``optuna.artifacts._upload.ARTIFACTS_ATTR_PREFIX``."""
    from autorl._optuna_compat import ARTIFACTS_ATTR_PREFIX

    study = optuna.create_study(study_name="art", storage=url)
    payload = tmp_path / "payload.bin"
    payload.write_bytes(b"x")
    artifact_id = optuna.artifacts.upload_artifact(
        artifact_store=InMemoryArtifactStore(), file_path=str(payload), study_or_trial=study
    )
    attrs = compat.study_storage(study).get_study_system_attrs(compat.study_id(study))
    assert json.loads(attrs[ARTIFACTS_ATTR_PREFIX + artifact_id])["artifact_id"] == artifact_id


def test_study_storage(url: str) -> None:
    """``Study._storage``."""
    study = optuna.create_study(study_name="s", storage=url)
    storage = compat.study_storage(study)
    assert isinstance(storage, optuna.storages.BaseStorage)
    assert storage.get_study_id_from_name("s") == compat.study_id(study)


def test_study_id_of_a_study_and_a_frozen_study(url: str) -> None:
    """``Study._study_id`` and ``FrozenStudy._study_id``."""
    storage = open_optuna_storage(url)
    first = optuna.create_study(study_name="a", storage=storage)
    second = optuna.create_study(study_name="b", storage=storage)
    assert compat.study_id(first) == storage.get_study_id_from_name("a")
    assert compat.study_id(second) == storage.get_study_id_from_name("b")
    frozen = {s.study_name: compat.study_id(s) for s in storage.get_all_studies()}
    assert frozen == {"a": compat.study_id(first), "b": compat.study_id(second)}
    compat.rdb_engine(storage).dispose()


def test_trial_id_of_a_trial_and_a_frozen_trial(url: str) -> None:
    """``Trial._trial_id`` and ``FrozenTrial._trial_id``."""
    optuna.create_study(study_name="other", storage=url).ask()  # trial ids are global, numbers per study
    study = optuna.create_study(study_name="t", storage=url)
    trial = study.ask()
    storage = compat.study_storage(study)
    expected = storage.get_trial_id_from_study_id_trial_number(compat.study_id(study), trial.number)
    assert compat.trial_id(trial) == expected
    assert compat.trial_id(study.get_trials()[0]) == expected


def test_rdb_storage_unwraps_the_cached_storage(url: str) -> None:
    """``optuna.storages._CachedStorage._backend``."""
    from_url = optuna.create_study(study_name="u", storage=url)
    assert not isinstance(compat.study_storage(from_url), optuna.storages.RDBStorage)  # the wrapper
    assert isinstance(compat.rdb_storage(from_url), optuna.storages.RDBStorage)
    assert isinstance(compat.rdb_storage(compat.study_storage(from_url)), optuna.storages.RDBStorage)
    rdb = open_optuna_storage(url)
    from_object = optuna.load_study(study_name="u", storage=rdb)
    assert compat.rdb_storage(from_object) is rdb
    assert compat.rdb_storage(rdb) is rdb
    with pytest.raises(TypeError, match="InMemoryStorage"):
        compat.rdb_storage(optuna.create_study())
    compat.rdb_engine(rdb).dispose()


def _check_engine_of_a_url_study(url: str) -> None:
    study = optuna.load_study(study_name="e", storage=url)  # wrapped in _CachedStorage
    engine = compat.rdb_engine(study)
    assert isinstance(engine, sa.Engine)
    assert engine.url.get_backend_name() == sa.make_url(url).get_backend_name()
    with engine.connect() as conn:
        assert conn.execute(sa.text("SELECT COUNT(*) FROM studies")).scalar() == 1
    engine.dispose()


def test_rdb_engine_of_a_study_from_a_sqlite_url(url: str) -> None:
    """``RDBStorage.engine`` behind ``_CachedStorage``: ``optuna.create_study(storage=URL)`` (SQLite)."""
    optuna.create_study(study_name="e", storage=url)
    _check_engine_of_a_url_study(url)


@pytest.mark.postgres
def test_rdb_engine_of_a_study_from_a_postgresql_url(postgres_url: str) -> None:
    """``RDBStorage.engine`` behind ``_CachedStorage``: ``optuna.create_study(storage=URL)`` (PostgreSQL)."""
    optuna.create_study(study_name="e", storage=postgres_url)
    _check_engine_of_a_url_study(postgres_url)


def test_heartbeat_trial_ids(url: str) -> None:
    """``optuna.storages._rdb.models.TrialHeartbeatModel`` (table ``trial_heartbeats``)."""
    storage = open_optuna_storage(url, heartbeat=HeartbeatSettings(interval=60))
    study = optuna.create_study(study_name="h", storage=storage)
    other = optuna.create_study(study_name="h2", storage=storage)
    sid = compat.study_id(study)
    beating, silent = storage.create_new_trial(sid), storage.create_new_trial(sid)
    elsewhere = storage.create_new_trial(compat.study_id(other))
    assert compat.heartbeat_trial_ids(storage) == set()
    storage.record_heartbeat(beating)
    storage.record_heartbeat(elsewhere)
    assert compat.heartbeat_trial_ids(storage) == {beating, elsewhere}
    assert compat.heartbeat_trial_ids(study) == {beating}  # a study: only its own trials
    assert silent not in compat.heartbeat_trial_ids(study)
    loaded = optuna.load_study(study_name="h2", storage=url)  # through _CachedStorage too
    assert compat.heartbeat_trial_ids(loaded) == {elsewhere}
    compat.rdb_engine(storage).dispose()


def test_filesystem_store_root(tmp_path: Path) -> None:
    """``FileSystemArtifactStore._base_path``."""
    store = optuna.artifacts.FileSystemArtifactStore(tmp_path)
    store.write("a", io.BytesIO(b"x"))
    assert compat.filesystem_store_root(store) == tmp_path
    assert (compat.filesystem_store_root(store) or Path()).joinpath("a").read_bytes() == b"x"
    assert compat.filesystem_store_root(InMemoryArtifactStore()) is None


def test_cache_alembic_scripts(tmp_path: Path) -> None:
    """``optuna.storages._rdb.storage._VersionManager._create_alembic_script``."""
    from optuna.storages._rdb.storage import _VersionManager

    original = _VersionManager._create_alembic_script
    with compat.cache_alembic_scripts():
        assert _VersionManager._create_alembic_script is not original
        for name in ("one", "two"):  # fresh databases still get the current schema
            storage = optuna.storages.RDBStorage(f"sqlite:///{tmp_path}/{name}.db")
            assert storage.get_current_version() == storage.get_head_version()
            compat.rdb_engine(storage).dispose()
    assert _VersionManager._create_alembic_script is original
