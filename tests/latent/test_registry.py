"""The registry contract, run over every (database, byte store) pair.

Databases: SQLite and PostgreSQL (a fresh database per test; skipped when no server answers,
unless ``AUTORL_REQUIRE_POSTGRES=1``). Stores: optuna's ``FileSystemArtifactStore`` and our
``InMemoryArtifactStore``. Multi-process behaviour is in ``test_multiprocess.py``.
"""

from __future__ import annotations

import io
import threading
import time
from typing import Any

import optuna
import pytest
import sqlalchemy as sa
import torch

from autorl._optuna_compat import rdb_engine, study_id, study_storage
from autorl.data import OfflineDataset
from autorl.errors import ArtifactError, NonFiniteLossError, RegistryError
from autorl.latent import REGISTRY_STUDY, CVAEConfig, CVAERegistry, cvae_key
from autorl.latent._db import artifacts_table
from tests.latent.latent_helpers import RegistryFactory, StoreHandle


def _row(reg: CVAERegistry, key: str) -> dict[str, Any]:
    with reg._engine.connect() as conn:
        m = conn.execute(sa.select(artifacts_table).where(artifacts_table.c.key == key)).mappings().one()
    return dict(m)


def _set_row(reg: CVAERegistry, key: str, **values: Any) -> None:
    with reg._engine.begin() as conn:
        conn.execute(sa.update(artifacts_table).where(artifacts_table.c.key == key).values(**values))


def test_trains_once_then_reuses(
    make_registry: RegistryFactory, store: StoreHandle, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    reg = make_registry()
    first = reg.get_or_train(tiny_cfg, tiny_ds, consumer="study#0", progress=False)
    assert (first.reused, first.steps, first.stop_reason, first.generation) == (False, 8, "fixed", 1)
    assert first.key == cvae_key(tiny_cfg, tiny_ds)
    assert first.seconds > 0 and first.seconds_saved == 0.0
    # a second process's registry on the same storage reuses it
    again = make_registry().get_or_train(tiny_cfg, tiny_ds, consumer="study#1", progress=False)
    assert (again.reused, again.key, again.artifact_id) == (True, first.key, first.artifact_id)
    assert again.seconds == first.seconds == again.seconds_saved
    for k, v in first.artifact.decoder_state.items():
        assert torch.equal(v, again.artifact.decoder_state[k])
    assert store.ids() == [first.artifact_id]
    # a retried consumer is not counted twice
    reg.get_or_train(tiny_cfg, tiny_ds, consumer="study#1", progress=False)
    uses = reg.uses(first.key)
    assert [(u.consumer, u.reused) for u in uses] == [("study#0", False), ("study#1", True)]
    entry = reg.show(first.key)
    assert (entry.status, entry.reuses, entry.seconds_saved) == ("ready", 1, pytest.approx(first.seconds))
    assert entry.key_document["training"]["fixed_steps"] == 8
    assert entry.summary["stop_reason"] == "fixed" and "loss_history" not in entry.summary
    assert [e.key for e in reg.list()] == [first.key]
    assert reg.list(status="failed") == []


def test_load_verifies_and_rejects_bad_keys(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    reg = make_registry()
    built = reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    art = reg.load(built.key)
    assert art.key == built.key and art.steps == 8 and art.recon_history is not None
    with pytest.raises(RegistryError, match="no CVAE with key"):
        reg.load("0" * 64)
    for bad in ("../../etc/passwd", "../" + built.key[3:], built.key.upper(), built.key + "/x"):
        with pytest.raises(RegistryError, match="invalid CVAE key"):
            reg.load(bad)
        with pytest.raises(RegistryError, match="invalid CVAE key"):
            reg.show(bad)


def test_corrupt_payload_is_detected_not_loaded(
    make_registry: RegistryFactory, store: StoreHandle, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    reg = make_registry()
    built = reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    data = bytearray(store.read(built.artifact_id))
    data[len(data) // 2] ^= 0xFF  # flip one byte
    store.overwrite(built.artifact_id, bytes(data))
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        reg.load(built.key)
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    # truncated (half-written) bytes fail the same way
    store.overwrite(built.artifact_id, bytes(data[: len(data) // 2]))
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        reg.load(built.key)
    # dropping the row lets the next call retrain
    assert reg.delete(built.key)
    again = reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    assert again.reused is False and reg.load(again.key).steps == 8


def test_missing_payload_and_tampered_artifact_id(
    make_registry: RegistryFactory, store: StoreHandle, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    reg = make_registry()
    built = reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    store.remove(built.artifact_id)
    with pytest.raises(ArtifactError, match="missing"):
        reg.load(built.key)
    _set_row(reg, built.key, artifact_id="../../../etc/passwd")
    with pytest.raises(ArtifactError, match="invalid artifact id"):
        reg.load(built.key)


def test_failed_build_is_recorded_retried_and_bounded(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry(max_failed_builds=2, lease_seconds=0.5)
    key = cvae_key(tiny_cfg, tiny_ds)

    def boom(*_a: object, **_k: object) -> None:
        raise NonFiniteLossError("CVAE loss became non-finite at step 3")

    monkeypatch.setattr("autorl.latent._train.fit_cvae", boom)
    with pytest.raises(NonFiniteLossError):
        reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    row = _row(reg, key)
    assert (row["status"], row["failures"], row["generation"]) == ("failed", 1, 1)
    assert "non-finite at step 3" in row["last_error"]
    with pytest.raises(RegistryError, match="not ready"):
        reg.load(key)
    # the next call retries (generation 2) …
    with pytest.raises(NonFiniteLossError):
        reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    assert (_row(reg, key)["failures"], _row(reg, key)["generation"]) == (2, 2)
    # … until the bound: then a clear error instead of another attempt
    monkeypatch.undo()
    with pytest.raises(RegistryError, match=r"2 failed builds \(limit 2\); last error: NonFiniteLossError"):
        reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    report = reg.gc(min_age_seconds=0.5)
    assert report.failed == (key,)
    ok = reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    assert ok.reused is False and ok.generation == 1


def test_one_failure_then_success(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry()
    monkeypatch.setattr("autorl.latent._train.fit_cvae", lambda *a, **k: (_ for _ in ()).throw(ValueError("x")))
    with pytest.raises(ValueError, match="x"):
        reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    monkeypatch.undo()
    ok = reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
    assert (ok.reused, ok.generation) == (False, 2)
    assert _row(reg, ok.key)["failures"] == 1


def test_payload_lives_in_the_registry_study_and_survives_user_study_deletion(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    storage = optuna.storages.RDBStorage(make_registry.url)
    user = optuna.create_study(study_name="user-study", storage=storage)
    reg = make_registry()
    built = reg.get_or_train(tiny_cfg, tiny_ds, consumer="user-study#0", progress=False)
    optuna.delete_study(study_name="user-study", storage=storage)
    assert user.study_name not in [s.study_name for s in optuna.get_all_study_summaries(storage)]
    assert reg.load(built.key).key == built.key
    registry_study = optuna.load_study(study_name=REGISTRY_STUDY, storage=storage)
    metas = optuna.artifacts.get_all_artifact_meta(registry_study)
    assert [(m.artifact_id, m.filename) for m in metas] == [(built.artifact_id, f"cvae-{built.key}.pt")]
    assert registry_study.user_attrs[f"cvae:{built.key}"]["artifact_id"] == built.artifact_id
    rdb_engine(storage).dispose()


def test_gc_keeps_referenced_and_removes_the_rest(
    make_registry: RegistryFactory, store: StoreHandle, tiny_ds: OfflineDataset
) -> None:
    reg = make_registry(lease_seconds=0.3)
    used = reg.get_or_train(CVAEConfig(fixed_steps=3, hidden_units=(8,), seed=1), tiny_ds, consumer="s#1")
    by_trial = reg.get_or_train(CVAEConfig(fixed_steps=3, hidden_units=(8,), seed=2), tiny_ds, progress=False)
    loose = reg.get_or_train(CVAEConfig(fixed_steps=3, hidden_units=(8,), seed=3), tiny_ds, progress=False)
    storage = optuna.storages.RDBStorage(make_registry.url)
    study = optuna.create_study(study_name="s", storage=storage)
    trial = study.ask()
    trial.set_user_attr("cvae_key", by_trial.key)
    rdb_engine(storage).dispose()
    assert reg.gc(min_age_seconds=3600).to_dict()["unreferenced"] == []  # too young
    time.sleep(0.4)
    dry = reg.gc(dry_run=True, min_age_seconds=0.3)
    assert dry.unreferenced == (loose.key,) and loose.artifact_id in store.ids()
    report = reg.gc(min_age_seconds=0.3)
    assert report.unreferenced == (loose.key,)
    assert sorted(e.key for e in reg.list()) == sorted([used.key, by_trial.key])
    assert loose.artifact_id not in store.ids()
    with pytest.raises(RegistryError, match="no CVAE"):
        reg.load(loose.key)


def test_concurrent_threads_train_once(
    make_registry: RegistryFactory, store: StoreHandle, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    registries = [make_registry() for _ in range(4)]
    make_registry()._ensure_tables()  # the contention under test is the claim, not table creation
    barrier = threading.Barrier(len(registries))
    results: list[Any] = [None] * len(registries)

    def worker(i: int) -> None:
        barrier.wait()
        results[i] = registries[i].get_or_train(tiny_cfg, tiny_ds, consumer=f"t{i}", progress=False)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(len(registries))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(r.reused for r in results) == [False, True, True, True]
    assert len({r.artifact_id for r in results}) == 1
    assert len(store.ids()) == 1


class _BlockingStore:
    """Delegates to a store; the first write blocks until released (a builder frozen mid-publish)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.entered = threading.Event()
        self.release = threading.Event()

    def open_reader(self, artifact_id: str) -> Any:
        return self.inner.open_reader(artifact_id)

    def write(self, artifact_id: str, content_body: Any) -> None:
        if not self.entered.is_set():
            self.entered.set()
            assert self.release.wait(60)
        self.inner.write(artifact_id, content_body)

    def remove(self, artifact_id: str) -> None:
        self.inner.remove(artifact_id)


def test_stale_builder_is_refused_at_publish(
    make_registry: RegistryFactory, store: StoreHandle, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    blocking = _BlockingStore(store.store)
    # A: short lease and no renewals, so once frozen in its upload its lease runs out
    reg_a = make_registry(blocking, lease_seconds=0.3, renew_seconds=1000.0)
    reg_b = make_registry(lease_seconds=5.0)
    out: dict[str, Any] = {}

    def run_a() -> None:
        try:
            out["a"] = reg_a.get_or_train(tiny_cfg, tiny_ds, consumer="a", progress=False)
        except BaseException as exc:
            out["a"] = exc

    t = threading.Thread(target=run_a)
    t.start()
    assert blocking.entered.wait(60), "A never reached its upload"
    # B waits out A's lease, takes the build over as generation 2 and publishes
    b = reg_b.get_or_train(tiny_cfg, tiny_ds, consumer="b", progress=False)
    assert (b.reused, b.generation) == (False, 2)
    blocking.release.set()
    t.join(60)
    a = out["a"]
    assert not isinstance(a, BaseException), a
    # A's publish UPDATE (keyed on generation 1) was refused; it loaded B's artifact instead
    assert (a.reused, a.superseded, a.artifact_id, a.generation) == (True, True, b.artifact_id, 2)
    assert store.ids() == [b.artifact_id]  # A's upload was removed
    assert _row(reg_b, b.key)["failures"] == 1  # the frozen build counts as one failed build


class _CrashingStore:
    """Writes half the payload, then fails (a crash or full disk mid-upload)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def open_reader(self, artifact_id: str) -> Any:
        return self.inner.open_reader(artifact_id)

    def write(self, artifact_id: str, content_body: Any) -> None:
        data = content_body.read()
        self.inner.write(artifact_id, io.BytesIO(data[: len(data) // 2]))
        raise OSError("No space left on device")

    def remove(self, artifact_id: str) -> None:
        self.inner.remove(artifact_id)


def test_half_written_upload_is_never_loaded(
    make_registry: RegistryFactory, store: StoreHandle, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    crashing = make_registry(_CrashingStore(store.store))
    with pytest.raises(RegistryError, match=r"publishing failed.*No space left"):
        crashing.get_or_train(tiny_cfg, tiny_ds, progress=False)
    key = cvae_key(tiny_cfg, tiny_ds)
    reg = make_registry()
    with pytest.raises(RegistryError, match="not ready"):
        reg.load(key)
    assert len(store.ids()) == 1  # the half-written bytes exist, but no row points at them
    ok = reg.get_or_train(tiny_cfg, tiny_ds, consumer="s#0", progress=False)
    assert (ok.reused, ok.generation) == (False, 2)
    assert reg.load(key).steps == 8
    report = reg.gc(min_age_seconds=reg.lease_seconds)
    assert len(report.orphan_payloads) == 1 and store.ids() == [ok.artifact_id]
    # the removed upload's attr goes too, so Optuna's own listing lists exactly what the store holds
    study = reg._registry_study()
    attrs = study_storage(study).get_study_system_attrs(study_id(study))
    assert f"artifacts:{report.orphan_payloads[0]}" not in attrs
    assert [m.artifact_id for m in optuna.artifacts.get_all_artifact_meta(study)] == [ok.artifact_id]


def test_waiter_times_out_with_a_clear_error(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    reg = make_registry()
    reg._ensure_tables()
    key = cvae_key(tiny_cfg, tiny_ds)
    from autorl.latent._claims import claim

    assert claim(  # a live lease held by someone else
        reg._engine,
        {"key": key, "status": "training", "generation": 1, "owner": "elsewhere:1", "progress_steps": 3, "failures": 0},
        lease_seconds=1e6,
    )
    with pytest.raises(RegistryError, match=r"timed out waiting for elsewhere:1.*step 3"):
        reg.get_or_train(tiny_cfg, tiny_ds, progress=False, wait_timeout=0.2)


def test_registry_without_store_is_read_only(db_url: str, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset) -> None:
    with CVAERegistry(db_url, None) as reg:
        assert reg.list() == []
        with pytest.raises(RegistryError, match="without an artifact store"):
            reg.get_or_train(tiny_cfg, tiny_ds, progress=False)
        # the failed attempt freed the key rather than holding it until a lease expires
        assert reg.list()[0].status == "failed"


def test_bad_storage_urls(tmp_path: Any) -> None:
    with pytest.raises(RegistryError, match="not a SQLAlchemy URL"):
        CVAERegistry("not a url", tmp_path)
    with pytest.raises(RegistryError, match="in-memory SQLite"):
        CVAERegistry("sqlite://", tmp_path)
    with pytest.raises(RegistryError, match="artifacts:"):
        CVAERegistry(f"sqlite:///{tmp_path}/x.db", 42)  # type: ignore[arg-type]


def test_deleted_and_reclaimed_key_refuses_the_old_builder(
    make_registry: RegistryFactory, store: StoreHandle, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset
) -> None:
    # ABA: the row is removed mid-build (`registry rm`) and claimed again, so the generation is
    # back to 1; the old builder must still be refused because the claim's owner differs
    a_store, b_store = _BlockingStore(store.store), _BlockingStore(store.store)
    reg_a = make_registry(a_store, renew_seconds=1000.0)
    reg_b = make_registry(b_store, renew_seconds=1000.0)
    out: dict[str, Any] = {}

    def run(name: str, reg: CVAERegistry) -> None:
        try:
            out[name] = reg.get_or_train(tiny_cfg, tiny_ds, consumer=name, progress=False)
        except BaseException as exc:
            out[name] = exc

    ta = threading.Thread(target=run, args=("a", reg_a))
    ta.start()
    assert a_store.entered.wait(60)
    assert make_registry().delete(cvae_key(tiny_cfg, tiny_ds))
    tb = threading.Thread(target=run, args=("b", reg_b))
    tb.start()
    assert b_store.entered.wait(60)  # B holds a fresh generation-1 claim, mid-publish
    a_store.release.set()  # A (also generation 1) publishes first: refused, its upload removed
    b_store.release.set()
    ta.join(60)
    tb.join(60)
    a, b = out["a"], out["b"]
    assert not isinstance(a, BaseException) and not isinstance(b, BaseException), out
    assert (b.reused, b.generation) == (False, 1)
    assert (a.reused, a.superseded, a.artifact_id) == (True, True, b.artifact_id)
    assert store.ids() == [b.artifact_id]
