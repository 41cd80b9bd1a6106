"""autorl._optuna_compat: one test per private Optuna name it wraps.

An Optuna upgrade that moves or renames one of them fails exactly the test named after it
(and the fix is in ``autorl/_optuna_compat.py`` alone), instead of failing a study.
"""

from __future__ import annotations

import datetime
import io
import json
import time
from pathlib import Path

import optuna
import pytest
import sqlalchemy as sa

from autorl import _optuna_compat as compat
from autorl._db import HeartbeatSettings
from autorl._optuna_compat import open_optuna_storage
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


def test_trial_heartbeats(url: str) -> None:
    """``optuna.storages._rdb.models.TrialHeartbeatModel`` (table ``trial_heartbeats``)."""
    storage = open_optuna_storage(url, heartbeat=HeartbeatSettings(interval=60))
    study = optuna.create_study(study_name="h", storage=storage)
    other = optuna.create_study(study_name="h2", storage=storage)
    sid = compat.study_id(study)
    beating, silent = storage.create_new_trial(sid), storage.create_new_trial(sid)
    elsewhere = storage.create_new_trial(compat.study_id(other))
    assert compat.trial_heartbeats(storage) == {}
    storage.record_heartbeat(beating)
    storage.record_heartbeat(elsewhere)
    assert compat.trial_heartbeats(storage).keys() == {beating, elsewhere}
    assert compat.trial_heartbeats(study).keys() == {beating}  # a study: only its own trials
    assert silent not in compat.trial_heartbeats(study)
    first = compat.trial_heartbeats(study)[beating]
    assert isinstance(first, datetime.datetime)
    time.sleep(1.1)  # SQLite's CURRENT_TIMESTAMP has whole seconds
    storage.record_heartbeat(beating)
    assert compat.trial_heartbeats(study)[beating] > first  # the last beat, in the database's clock
    loaded = optuna.load_study(study_name="h2", storage=url)  # through _CachedStorage too
    assert compat.trial_heartbeats(loaded).keys() == {elsewhere}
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


@pytest.mark.parametrize(
    ("name", "action"),
    [
        ("_create_new_trial", lambda study: study.ask()),
        ("_get_trials", lambda study: study.get_trials()),
        ("_set_trial_param", lambda study: study.ask().suggest_float("x", 0.0, 1.0)),
        ("_get_best_trial_id", lambda study: study.best_trial),
        ("_get_stale_trial_ids", lambda study: optuna.storages.fail_stale_trials(study)),
    ],
)
def test_cached_storage_calls_the_private_methods_the_retrying_storage_overrides(
    url: str, monkeypatch: pytest.MonkeyPatch, name: str, action: object
) -> None:
    """``optuna.storages._CachedStorage`` reaches its ``RDBStorage`` backend through these private
    methods (``_create_new_trial``, ``_get_trials``, ``_set_trial_param``, ``_get_best_trial_id``,
    ``_get_stale_trial_ids``; Optuna 4.9.0); ``autorl._optuna_compat.RetryingRDBStorage`` overrides each to
    retry blips, so a rename would silently drop the retries of a running trial's calls."""
    import warnings

    storage = open_optuna_storage(url, heartbeat=HeartbeatSettings(interval=60))
    cls = compat.RetryingRDBStorage
    assert name in vars(cls) and callable(getattr(optuna.storages.RDBStorage, name))
    study = optuna.create_study(study_name="cached", storage=storage, direction="maximize")
    assert isinstance(compat.study_storage(study), optuna.storages._CachedStorage)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        study.tell(study.ask(), 1.0)
    original = getattr(cls, name)
    seen: list[str] = []

    def spy(self: object, *a: object, **k: object) -> object:
        seen.append(name)
        return original(self, *a, **k)

    monkeypatch.setattr(cls, name, spy)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ask() outside optimize() with heartbeats; fail_stale_trials is experimental
        action(study)  # type: ignore[operator]
    assert name in seen
    compat.rdb_engine(storage).dispose()


def test_write_finished_trial_attr(url: str) -> None:
    """``optuna.storages._rdb.models.TrialUserAttributeModel`` / ``TrialSystemAttributeModel`` rows,
    and ``_CachedStorage._studies[…].unfinished_trial_ids`` (the cache re-reads the trial)."""
    study = optuna.create_study(study_name="done", storage=url, direction="maximize")
    other = optuna.create_study(study_name="other", storage=url)
    trial = study.ask()
    trial.set_user_attr("kept", {"a": 1})
    study.tell(trial, 1.0)
    frozen = study.get_trials()[0]  # cached now: a finished trial is never re-read by Optuna itself
    with pytest.raises(RuntimeError):  # what Optuna does: finished trials are read-only
        compat.study_storage(study).set_trial_user_attr(compat.trial_id(frozen), "x", 1)
    compat.write_finished_trial_attr(study, frozen, "test_seeds", [100, 101])  # insert
    compat.write_finished_trial_attr(study, frozen, "kept", {"a": 2, "b": [1.5, None]})  # update in place
    compat.write_finished_trial_attr(study, compat.trial_id(frozen), "artifacts:x", None, system=True)
    assert study.get_trials()[0].user_attrs == {"kept": {"a": 2, "b": [1.5, None]}, "test_seeds": [100, 101]}
    fresh = optuna.load_study(study_name="done", storage=url).trials[0]
    assert fresh.user_attrs["test_seeds"] == [100, 101]
    assert fresh.system_attrs["artifacts:x"] is None
    assert fresh.state == optuna.trial.TrialState.COMPLETE and fresh.value == 1.0
    with compat.rdb_engine(study).connect() as conn:  # one row per (trial, key), JSON as Optuna writes it
        rows = conn.execute(sa.text("SELECT key, value_json FROM trial_user_attributes ORDER BY key")).all()
    assert [tuple(r) for r in rows] == [("kept", json.dumps({"a": 2, "b": [1.5, None]})), ("test_seeds", "[100, 101]")]
    with pytest.raises(KeyError, match="no trial with id"):
        compat.write_finished_trial_attr(other, frozen, "x", 1)  # not that study's trial
    with pytest.raises(TypeError):
        compat.write_finished_trial_attr(study, frozen, "x", object())
    compat.rdb_engine(study).dispose()


def test_remove_system_attr(url: str) -> None:
    """``TrialSystemAttributeModel`` / ``StudySystemAttributeModel`` rows deleted, and the cache re-reads the trial."""
    study = optuna.create_study(study_name="done", storage=url)
    other = optuna.create_study(study_name="other", storage=url)
    trial = study.ask()
    trial.storage.set_trial_system_attr(trial._trial_id, "artifacts:a", {"artifact_id": "a"})
    trial.storage.set_trial_system_attr(trial._trial_id, "keep", 1)
    study.tell(trial, 1.0)
    compat.study_storage(study).set_study_system_attr(compat.study_id(study), "artifacts:s", {"artifact_id": "s"})
    frozen = study.get_trials()[0]
    assert compat.remove_system_attr(study, "artifacts:a", trial=frozen) is True
    assert compat.remove_system_attr(study, "artifacts:a", trial=compat.trial_id(frozen)) is False  # gone already
    assert study.get_trials()[0].system_attrs == {"keep": 1}  # the study's own cache
    assert optuna.load_study(study_name="done", storage=url).trials[0].system_attrs == {"keep": 1}
    assert compat.remove_system_attr(study, "artifacts:s") is True
    assert "artifacts:s" not in compat.study_storage(study).get_study_system_attrs(compat.study_id(study))
    with pytest.raises(KeyError, match="no trial with id"):
        compat.remove_system_attr(other, "keep", trial=frozen)
    compat.rdb_engine(study).dispose()


def test_start_storage_proxy_serves_the_uncached_storage(tmp_path: Path) -> None:
    """``optuna.storages._grpc.server.make_server`` (Optuna 4.9.0): a study through the proxy is the
    database's, and a finished trial's attr written beside the proxy is read back through a new client."""
    from autorl._optuna_compat import open_proxy_storage, start_storage_proxy
    from autorl.testing import free_port

    url = f"sqlite:///{tmp_path}/proxy.db"
    port = free_port()
    server = start_storage_proxy(url, host="127.0.0.1", port=port, threads=2)
    try:
        through = optuna.create_study(study_name="p", storage=open_proxy_storage(f"127.0.0.1:{port}"))
        through.tell(through.ask(), 1.5)
        direct = optuna.load_study(study_name="p", storage=url)
        assert [t.value for t in direct.trials] == [1.5]
        compat.write_finished_trial_attr(direct, direct.trials[0], "note", "after")
        again = optuna.load_study(study_name="p", storage=open_proxy_storage(f"127.0.0.1:{port}"))
        assert again.trials[0].user_attrs["note"] == "after"  # the server side holds no cache
    finally:
        server.stop(grace=None)
