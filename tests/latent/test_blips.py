"""Database blips in the registry protocol: every step retries a dropped connection, and a step
whose commit went through although its reply was lost is recognised (never mistaken for a
lost race: no waiting on one's own lease, no discarding one's own published payload)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import psycopg
import pytest
import sqlalchemy as sa

from autorl.data import OfflineDataset
from autorl.latent import CVAEConfig, _claims, _registry, cvae_key
from autorl.latent._db import artifacts_table
from tests.latent.latent_helpers import RegistryFactory, StoreHandle


def _blip() -> sa.exc.OperationalError:
    return sa.exc.OperationalError(
        "UPDATE …", {}, psycopg.OperationalError("server closed the connection unexpectedly")
    )


def _flaky(
    monkeypatch: pytest.MonkeyPatch, module: Any, name: str, *, fails: int = 1, commit_first: bool = False
) -> list[int]:
    """``module.name`` fails ``fails`` times with a dropped connection (after running, with
    ``commit_first``: the commit happened, the reply was lost)."""
    original: Callable[..., Any] = getattr(module, name)
    calls: list[int] = []

    def flaky(*a: Any, **k: Any) -> Any:
        calls.append(1)
        if len(calls) <= fails:
            if commit_first:
                original(*a, **k)
            raise _blip()
        return original(*a, **k)

    monkeypatch.setattr(module, name, flaky)
    return calls


def _row(reg: Any, key: str) -> dict[str, Any]:
    with reg._engine.connect() as conn:
        return dict(conn.execute(sa.select(artifacts_table).where(artifacts_table.c.key == key)).mappings().one())


def test_reads_in_the_wait_loop_are_retried(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry()
    calls = _flaky(monkeypatch, _registry, "read_row", fails=3)
    res = reg.get_or_train(tiny_cfg, tiny_ds, consumer="c#0", progress=False)
    assert res.reused is False and len(calls) >= 4


def test_a_claim_whose_reply_was_lost_is_recognised_as_ours(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry(lease_seconds=60.0)
    calls = _flaky(monkeypatch, _registry, "claim", commit_first=True)
    # the retry's INSERT finds the row (ours): without recognising the owner token this call
    # would wait out its own 60 s lease
    res = reg.get_or_train(tiny_cfg, tiny_ds, progress=False, wait_timeout=5.0)
    assert (res.reused, res.generation) == (False, 1) and len(calls) == 2
    assert _row(reg, res.key)["failures"] == 0


def test_a_takeover_whose_reply_was_lost_is_recognised_as_ours(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry(lease_seconds=60.0)
    reg._ensure_tables()
    key = cvae_key(tiny_cfg, tiny_ds)
    _claims.claim(
        reg._engine, {"key": key, "status": "failed", "generation": 1, "owner": "x:1", "failures": 1}, lease_seconds=0
    )
    calls = _flaky(monkeypatch, _registry, "take_over", commit_first=True)
    res = reg.get_or_train(tiny_cfg, tiny_ds, progress=False, wait_timeout=5.0)
    assert (res.reused, res.generation) == (False, 2) and len(calls) == 2


def test_a_publish_whose_reply_was_lost_keeps_its_payload(
    make_registry: RegistryFactory,
    store: StoreHandle,
    tiny_cfg: CVAEConfig,
    tiny_ds: OfflineDataset,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    reg = make_registry()
    calls = _flaky(monkeypatch, _registry, "publish_ready", commit_first=True)
    res = reg.get_or_train(tiny_cfg, tiny_ds, consumer="c#0", progress=False)
    # the retried UPDATE matched nothing (the row is already ready): that is not a refusal
    assert (res.reused, res.generation) == (False, 1) and len(calls) == 2
    assert store.ids() == [res.artifact_id]
    row = _row(reg, res.key)
    assert (row["status"], row["artifact_id"], row["failures"]) == ("ready", res.artifact_id, 0)
    assert make_registry().get_or_train(tiny_cfg, tiny_ds, progress=False).artifact_id == res.artifact_id


def test_publish_and_use_records_retry_blips(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry()
    pub = _flaky(monkeypatch, _registry, "publish_ready", fails=2)
    use = _flaky(monkeypatch, _registry, "record_use", fails=2)
    touch = _flaky(monkeypatch, _registry, "touch_ready", fails=2)
    res = reg.get_or_train(tiny_cfg, tiny_ds, consumer="c#0", progress=False)
    again = make_registry().get_or_train(tiny_cfg, tiny_ds, consumer="c#1", progress=False)
    assert (res.reused, again.reused) == (False, True)
    assert (len(pub), len(touch)) == (3, 3) and len(use) == 4
    assert [u.consumer for u in reg.uses(res.key)] == ["c#0", "c#1"]


def test_lease_renewal_retries_blips(
    make_registry: RegistryFactory, tiny_cfg: CVAEConfig, tiny_ds: OfflineDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    reg = make_registry()
    reg._ensure_tables()
    key = cvae_key(tiny_cfg, tiny_ds)
    assert _claims.claim(
        reg._engine, {"key": key, "status": "training", "generation": 1, "owner": "me:1"}, lease_seconds=5
    )
    lease = _claims.Lease(reg._engine, key, 1, "me:1", seconds=5.0, every=100.0)
    calls = _flaky(monkeypatch, _claims, "db_now", fails=3)
    assert lease.renew() is True and len(calls) >= 4 and not lease.lost.is_set()
    lost = _claims.Lease(reg._engine, key, 1, "someone-else:2", seconds=5.0, every=100.0)
    assert lost.renew() is False and lost.lost.is_set()
