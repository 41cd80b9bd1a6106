"""Optuna's gRPC storage proxy as autorl's storage (issue 28): heartbeats and the reaper do not depend on it.

``GrpcStorageProxy`` records no heartbeat and caches finished trials, so a worker behind it
records its trials' heartbeats through its own short-lived connections, into Optuna's
``trial_heartbeats`` table, and the reaper reads them there: a trial that beats for twice the
grace period is left alone, one whose worker went silent is failed and re-queued.
"""

from __future__ import annotations

import builtins
import time
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.trial import TrialState
from typer.testing import CliRunner

from autorl._db import HeartbeatSettings
from autorl._optuna_compat import open_optuna_storage, open_proxy_storage, parse_proxy_address
from autorl.cli import app
from autorl.errors import ConfigError, RegistryError
from autorl.study._batched import TrialHeartbeats
from autorl.study._reaper import mark_study, reap_orphans
from autorl.testing import StorageProxy, free_port

GRACE = 2


@pytest.mark.postgres
def test_heartbeats_behind_the_proxy_keep_a_long_trial_alive_and_a_silent_one_is_reaped(postgres_url: str) -> None:
    proxy = StorageProxy(postgres_url, connections=2)
    try:
        heartbeat = HeartbeatSettings(interval=1, grace_period=GRACE, max_retry=1)
        direct = optuna.create_study(
            study_name="p", storage=open_optuna_storage(postgres_url, heartbeat=heartbeat), direction="maximize"
        )
        mark_study(direct, heartbeat)
        through = optuna.load_study(study_name="p", storage=open_proxy_storage(proxy.address))
        trial = through.ask()
        beats = TrialHeartbeats(direct)  # what the runner does behind the proxy
        beats.add(trial)
        time.sleep(2 * GRACE + 1)  # twice the grace period, beating
        assert reap_orphans(direct, GRACE) == []
        assert direct.get_trials()[0].state == TrialState.RUNNING
        beats.remove(trial)  # the worker goes silent (as a SIGKILLed one does)
        beats.close()
        time.sleep(GRACE + 1.5)
        reaped = [t.number for t in _reaped(direct)]
        assert reaped == [trial.number]
        fresh = optuna.load_study(study_name="p", storage=open_proxy_storage(proxy.address)).get_trials()
        assert fresh[0].state == TrialState.FAIL and fresh[1].state == TrialState.WAITING  # re-queued
    finally:
        proxy.stop()


def _reaped(study: optuna.Study) -> list[Any]:
    reap_orphans(study, GRACE)
    return [t for t in study.get_trials() if t.state == TrialState.FAIL]


@pytest.mark.parametrize("address", ["db-proxy", "db-proxy:0", "db-proxy:http", ":13000", "a:70000"])
def test_a_malformed_proxy_address_is_a_config_error(address: str) -> None:
    with pytest.raises(ConfigError, match=r"storage\.proxy: expected HOST:PORT"):
        parse_proxy_address(address)
    assert parse_proxy_address("[::1]:13000") == ("::1", 13000)
    assert parse_proxy_address("db-proxy:13000") == ("db-proxy", 13000)


def test_no_proxy_answering_is_one_line_within_the_timeout() -> None:
    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(RegistryError, match=rf"no storage proxy answers at 127.0.0.1:{port} within 1 s; start one"):
        open_proxy_storage(f"127.0.0.1:{port}", timeout=1)
    assert time.monotonic() - t0 < 10


def test_a_missing_grpcio_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    real = builtins.__import__

    def no_grpc(name: str, *a: Any, **k: Any) -> Any:
        if name == "grpc" or name.startswith("grpc."):
            raise ImportError("No module named 'grpc'", name="grpc")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_grpc)
    with pytest.raises(
        RegistryError, match=r"needs grpcio and protobuf \(grpc is missing\): pip install 'autorl\[grpc\]'"
    ):
        open_proxy_storage("127.0.0.1:13000")


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--storage-proxy", "nonsense"], "storage.proxy: expected HOST:PORT"),
        (["--storage-proxy", "127.0.0.1:{port}"], "no storage proxy answers at 127.0.0.1:{port}"),
    ],
)
def test_optimize_with_a_bad_proxy_is_one_line_exit_2(
    extra: list[str], expected: str, spec_data: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import yaml

    port = free_port()
    monkeypatch.setenv("AUTORL_DB_CONNECT_TIMEOUT", "1")
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump(spec_data()))
    args = ["optimize", str(spec), *(e.format(port=port) for e in extra)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and expected.format(port=port) in lines[0], res.output
    assert not list(tmp_path.glob("**/*.db")), "nothing written"


def test_the_spec_field_is_checked_at_parse_time(spec_data: Any) -> None:
    from autorl.errors import SpecError
    from autorl.study import parse_spec

    data = spec_data()
    data["storage"]["proxy"] = "db-proxy"
    with pytest.raises(SpecError, match=r"storage\.proxy: .*expected HOST:PORT"):
        parse_spec(data)
    data["storage"]["proxy"] = "db-proxy:13000"
    assert parse_spec(data).storage.proxy == "db-proxy:13000"
