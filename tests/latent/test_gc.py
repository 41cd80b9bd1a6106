"""The registry deletes only what it should: ``delete``/``gc`` and ``autorl registry rm|gc``.

* a payload is removed only if its artifact id is an Optuna uuid of the registry study (a
  tampered row cannot point a removal at another file or at a user study's artifact);
* gc refuses a minimum age below the lease, skips live leases and recently loaded artifacts
  (``last_used_at``, database time), and its ``DELETE`` re-checks all of it;
* a consumer records its use *before* it loads, so a gc racing a load never removes it;
* ``last_used_at`` is added to an existing table by a migration.

Run over every (database, byte store) pair, as the contract suite.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import optuna
import pytest
import sqlalchemy as sa
from typer.testing import CliRunner

from autorl.data import OfflineDataset, make_synthetic_dataset, save_dataset
from autorl.errors import ArtifactError, RegistryError
from autorl.latent import CVAEConfig, CVAERegistry, cvae_key
from autorl.latent._db import ARTIFACTS_TABLE, artifacts_table, ensure_tables, uses_table
from tests.latent.latent_helpers import RegistryFactory, StoreHandle


def _set_row(reg: CVAERegistry, key: str, **values: Any) -> None:
    with reg._engine.begin() as conn:
        conn.execute(sa.update(artifacts_table).where(artifacts_table.c.key == key).values(**values))


def _row(reg: CVAERegistry, key: str) -> dict[str, Any] | None:
    with reg._engine.connect() as conn:
        m = conn.execute(sa.select(artifacts_table).where(artifacts_table.c.key == key)).mappings().first()
    return dict(m) if m is not None else None


def _cfg(seed: int) -> CVAEConfig:
    return CVAEConfig(fixed_steps=3, hidden_units=(8,), batch_size=16, seed=seed)


def _age(reg: CVAERegistry, key: str, seconds: float) -> None:
    """Make ``key`` look published (and last used) ``seconds`` ago, by the database's clock."""
    from autorl._db import read_db_now

    old = read_db_now(reg._engine) - seconds
    _set_row(reg, key, ready_at=old, last_used_at=old, created_at=old)


def _user_artifact(url: str, store: Any, tmp_path: Path) -> str:
    """An artifact of a *user* study in the same store (a valid uuid that is not the registry's)."""
    study = optuna.create_study(study_name="user-study", storage=url)
    path = tmp_path / "user-payload.bin"
    path.write_bytes(b"a user's own artifact")
    return str(optuna.artifacts.upload_artifact(artifact_store=store, file_path=str(path), study_or_trial=study))


# -- artifact ids are validated before every removal -----------------------------------------
def test_delete_never_removes_a_payload_outside_the_registry_study(
    make_registry: RegistryFactory, store: StoreHandle, tiny_ds: OfflineDataset, tmp_path: Path
) -> None:
    reg = make_registry()
    a = reg.get_or_train(_cfg(1), tiny_ds, progress=False)
    b = reg.get_or_train(_cfg(2), tiny_ds, progress=False)
    foreign = _user_artifact(make_registry.url, store.store, tmp_path)
    assert foreign in store.ids()
    # a row pointing at a user study's artifact: the row goes, the user's artifact stays
    _set_row(reg, a.key, artifact_id=foreign)
    assert reg.delete(a.key)
    assert _row(reg, a.key) is None
    assert foreign in store.ids() and store.read(foreign) == b"a user's own artifact"
    assert a.artifact_id in store.ids()  # not the row's payload any more: left for gc's orphan scan
    # a row pointing outside the store (path traversal) or at garbage: nothing is removed
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    for bad in (f"../{victim.name}", f"../../{tmp_path.name}/{victim.name}", "not-a-uuid"):
        _set_row(reg, b.key, artifact_id=bad)
        before = sorted(store.ids())
        entry = reg.show(b.key)
        assert entry.artifact_id == bad
        assert reg.delete(b.key)
        assert victim.read_text() == "keep me" and sorted(store.ids()) == before
        again = reg.get_or_train(_cfg(2), tiny_ds, progress=False)  # retrains under the same key
        assert again.reused is False
    # the orphan scan removes only registry artifacts, never the user's
    report = reg.gc(min_age_seconds=reg.lease_seconds)
    assert foreign not in report.orphan_payloads and foreign in store.ids()
    assert a.artifact_id in report.orphan_payloads and a.artifact_id not in store.ids()


def test_gc_never_removes_a_payload_outside_the_registry_study(
    make_registry: RegistryFactory, store: StoreHandle, tiny_ds: OfflineDataset, tmp_path: Path
) -> None:
    reg = make_registry(lease_seconds=0.2)
    loose = reg.get_or_train(_cfg(3), tiny_ds, progress=False)
    foreign = _user_artifact(make_registry.url, store.store, tmp_path)
    _set_row(reg, loose.key, artifact_id=foreign)
    _age(reg, loose.key, 10)
    report = reg.gc(min_age_seconds=1)
    assert report.unreferenced == (loose.key,)  # the row is the registry's own
    assert foreign in store.ids()  # the user's payload is not


# -- min age ------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [0, 0.5, -1, float("nan"), "3600", True])
def test_gc_refuses_a_minimum_age_below_the_lease(make_registry: RegistryFactory, bad: Any) -> None:
    reg = make_registry(lease_seconds=1.0)
    with pytest.raises(RegistryError, match="min_age_seconds: must be"):
        reg.gc(min_age_seconds=bad)
    reg.gc(min_age_seconds=1.0)  # the lease itself is fine


# -- live leases and recent use ------------------------------------------------------------------
def test_gc_skips_live_leases_and_recently_loaded_artifacts(
    make_registry: RegistryFactory, store: StoreHandle, tiny_ds: OfflineDataset
) -> None:
    reg = make_registry(lease_seconds=1.0)
    reg._ensure_tables()
    from autorl.latent._claims import claim

    live_key = cvae_key(_cfg(9), tiny_ds)
    claim(
        reg._engine, {"key": live_key, "status": "training", "generation": 1, "owner": "elsewhere:1"}, lease_seconds=60
    )
    _set_row(reg, live_key, created_at=0.0)  # created long ago, but its lease is live
    used = reg.get_or_train(_cfg(4), tiny_ds, progress=False)
    idle = reg.get_or_train(_cfg(5), tiny_ds, progress=False)
    for key in (used.key, idle.key):
        _age(reg, key, 100)  # published long ago, no consumer, no trial references
    reg.load(used.key)  # … but loaded just now
    row = _row(reg, used.key)
    assert row is not None and row["last_used_at"] > row["ready_at"] + 50
    report = reg.gc(min_age_seconds=10)
    assert report.unreferenced == (idle.key,)
    assert report.abandoned == ()
    assert {e.key for e in reg.list()} == {live_key, used.key}
    assert used.artifact_id in store.ids() and idle.artifact_id not in store.ids()
    # a build whose lease expired less than min_age ago is kept; one expired long ago goes
    _set_row(reg, live_key, lease_expires=time.time() - 5)
    assert reg.gc(min_age_seconds=10).abandoned == ()
    _set_row(reg, live_key, lease_expires=time.time() - 50)
    assert reg.gc(min_age_seconds=10).abandoned == (live_key,)


def test_gc_loses_the_race_against_a_use_recorded_after_it_read_the_rows(
    make_registry: RegistryFactory, store: StoreHandle, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry(lease_seconds=1.0)
    other = make_registry(lease_seconds=1.0)
    built = reg.get_or_train(_cfg(6), tiny_ds, progress=False)
    _age(reg, built.key, 100)
    loaded: list[Any] = []

    def a_consumer_loads_it_meanwhile() -> set[str]:  # gc has read the rows; it now scans trials
        loaded.append(other.get_or_train(_cfg(6), tiny_ds, consumer="late#1", progress=False))
        return set()

    monkeypatch.setattr(reg, "_trial_references", a_consumer_loads_it_meanwhile)
    report = reg.gc(min_age_seconds=10)
    assert loaded[0].reused is True
    assert report.unreferenced == ()  # the DELETE re-checked and refused
    assert reg.load(built.key).key == built.key and built.artifact_id in store.ids()


def test_a_consumer_records_its_use_before_it_loads(
    make_registry: RegistryFactory, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry()
    built = reg.get_or_train(_cfg(7), tiny_ds, progress=False)
    consumer = make_registry()
    original = consumer._load_row
    seen: dict[str, Any] = {}

    def load_row(row: dict[str, Any]) -> Any:
        with consumer._engine.connect() as conn:
            seen["uses"] = conn.execute(sa.select(uses_table.c.consumer).where(uses_table.c.key == row["key"])).all()
        seen["row"] = _row(consumer, str(row["key"]))
        return original(row)

    monkeypatch.setattr(consumer, "_load_row", load_row)
    res = consumer.get_or_train(_cfg(7), tiny_ds, consumer="study#3", progress=False)
    assert res.reused and res.key == built.key
    assert [u[0] for u in seen["uses"]] == ["study#3"]  # recorded before the payload was read
    assert seen["row"]["last_used_at"] >= seen["row"]["ready_at"]


def test_a_failed_load_does_not_leave_its_use_behind(
    make_registry: RegistryFactory, store: StoreHandle, tiny_ds: OfflineDataset
) -> None:
    reg = make_registry()
    built = reg.get_or_train(_cfg(8), tiny_ds, consumer="first#0", progress=False)
    store.overwrite(built.artifact_id, b"corrupt")
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        reg.get_or_train(_cfg(8), tiny_ds, consumer="second#1", progress=False)
    assert [u.consumer for u in reg.uses(built.key)] == ["first#0"]


def test_a_load_after_gc_removed_the_row_retrains(
    make_registry: RegistryFactory, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    # gc wins the race: the consumer's touch finds no row, it re-reads and trains anew
    reg = make_registry()
    first = reg.get_or_train(_cfg(10), tiny_ds, progress=False)
    from autorl.latent import _registry

    original = _registry.touch_ready

    def gc_first(engine: Any, row: dict[str, Any]) -> bool:
        if not getattr(gc_first, "done", False):
            gc_first.done = True  # type: ignore[attr-defined]
            assert make_registry().delete(str(row["key"]))
        return original(engine, row)

    monkeypatch.setattr(_registry, "touch_ready", gc_first)
    again = reg.get_or_train(_cfg(10), tiny_ds, progress=False)
    assert again.reused is False and again.artifact_id != first.artifact_id


# -- the migration -------------------------------------------------------------------------------
def test_last_used_at_is_added_to_an_existing_table(db_url: str, tiny_ds: OfflineDataset, tmp_path: Path) -> None:
    from autorl._db import create_engine

    engine = create_engine(db_url)
    old = sa.MetaData()
    sa.Table(ARTIFACTS_TABLE, old, *(c.copy() for c in artifacts_table.columns if c.name != "last_used_at"))
    sa.Table(uses_table.name, old, *(c.copy() for c in uses_table.columns))
    old.create_all(engine)
    with engine.begin() as conn:
        conn.execute(
            sa.text(
                f"INSERT INTO {ARTIFACTS_TABLE} (key, status, generation, progress_steps, failures, created_at, "
                "updated_at) VALUES ('" + "a" * 64 + "', 'failed', 1, 0, 1, 1.0, 1.0)"
            )
        )
    assert "last_used_at" not in {c["name"] for c in sa.inspect(engine).get_columns(ARTIFACTS_TABLE)}
    ensure_tables(engine)
    ensure_tables(engine)  # idempotent
    assert "last_used_at" in {c["name"] for c in sa.inspect(engine).get_columns(ARTIFACTS_TABLE)}
    engine.dispose()
    with CVAERegistry(db_url, tmp_path / "artifacts", lease_seconds=1.0) as reg:
        assert [(e.key, e.status, e.last_used_at) for e in reg.list()] == [("a" * 64, "failed", None)]
        built = reg.get_or_train(_cfg(11), tiny_ds, progress=False)
        assert reg.show(built.key).last_used_at is not None
        assert reg.gc(min_age_seconds=1.0).failed == ("a" * 64,)


# -- the CLI -------------------------------------------------------------------------------------
def test_cli_registry_gc_validates_min_age_and_rm_keeps_foreign_payloads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from autorl.cli import app

    runner = CliRunner()
    ds = tmp_path / "reach.h5"
    save_dataset(make_synthetic_dataset(n_episodes=4, seed=0), ds)
    url = f"sqlite:///{tmp_path}/studies.db"
    storage, artifacts = ["--storage", url], ["--artifacts", str(tmp_path / "artifacts")]
    pretrain = ["pretrain", "--dataset", str(ds), *storage, *artifacts, "--hidden-units", "8", "--batch-size", "16"]
    res = runner.invoke(app, [*pretrain, "--fixed-steps", "3", "--no-progress", "--json"])
    assert res.exit_code == 0, res.output
    key = json.loads(res.stdout)["key"]
    for value in ("0", "59.9", "-5", "nan"):
        bad = runner.invoke(app, ["registry", "gc", *storage, *artifacts, "--min-age", value])
        assert bad.exit_code == 2, bad.output
        assert bad.stderr.strip().splitlines() == [
            f"error: --min-age: must be at least the lease (60 s; AUTORL_CVAE_LEASE_SECONDS), got {float(value):g}"
        ]
    ok = runner.invoke(app, ["registry", "gc", *storage, *artifacts, "--min-age", "60", "--json"])
    assert ok.exit_code == 0 and json.loads(ok.stdout)["unreferenced"] == []  # too young
    monkeypatch.setenv("AUTORL_CVAE_LEASE_SECONDS", "2")
    assert runner.invoke(app, ["registry", "gc", *storage, *artifacts, "--min-age", "2"]).exit_code == 0
    # rm of a row whose artifact id points outside the store removes the row only
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    with CVAERegistry(url, None) as reg:
        _set_row(reg, key, artifact_id="../victim.txt")
    rm = runner.invoke(app, ["registry", "rm", key, *storage, *artifacts])
    assert rm.exit_code == 0 and key in rm.stdout
    assert victim.read_text() == "keep me"
    bad_key = runner.invoke(app, ["registry", "rm", "../../etc/passwd", *storage, *artifacts])
    assert bad_key.exit_code == 2 and "invalid CVAE key" in bad_key.stderr


def test_discard_refuses_invalid_ids_directly(make_registry: RegistryFactory, store: StoreHandle) -> None:
    reg = make_registry()
    store.store.write("0" * 8 + "-0000-4000-8000-" + "0" * 12, io.BytesIO(b"x"))  # valid uuid, not registered
    for bad in ("../x", "", None, 42, "0" * 8 + "-0000-4000-8000-" + "0" * 12):
        assert reg._discard_payload(bad) is False
    assert "0" * 8 + "-0000-4000-8000-" + "0" * 12 in store.ids()
