"""Optuna's gRPC storage proxy: serve one database to many workers, and reach it from a worker.

Optuna's answer for many processing nodes (``optuna.storages.run_grpc_proxy_server`` and
``GrpcStorageProxy``, Optuna ≥ 4.2): workers send their storage calls over gRPC to a few proxy
processes, and only those hold database connections. ``autorl storage-proxy`` runs
:func:`serve_storage_proxy`; a worker given ``storage.proxy`` (``--storage-proxy HOST:PORT``)
opens :func:`open_proxy_storage` for its trial loop.

Two things the proxy does not do, and how autorl does without them (DESIGN.md §5, issue 28):

* **heartbeats**: ``GrpcStorageProxy`` is no ``BaseHeartbeat``, so ``study.optimize`` records
  none. The worker records its trials' heartbeats itself, into Optuna's own ``trial_heartbeats``
  table, through its few direct connections (``RDBStorage.record_heartbeat``), and its reaper
  reads them there: a worker behind the proxy and one on the database see each other's trials.
* **fresh finished trials**: the client caches a finished trial for good. What autorl writes to
  finished trials (a removed policy, test scores) goes through the direct connections, and every
  reader of those writes (keeping policies, held-out tests, reports) reads the database directly.
  The proxy serves the *uncached* storage, so its answers are never older than the database.

``make_server`` is private in Optuna 4.9.0 (``optuna.storages._grpc.server``); it is the public
``run_grpc_proxy_server`` minus its final ``wait_for_termination``, used so that the command can
say when it listens.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from autorl._db import connect_timeout
from autorl._redact import redact_url
from autorl.errors import ConfigError, RegistryError

if TYPE_CHECKING:
    import optuna

__all__ = ["GRPC_HINT", "open_proxy_storage", "parse_proxy_address", "serve_storage_proxy", "start_storage_proxy"]

GRPC_HINT = "pip install 'autorl[grpc]'"
"""How to get what the proxy needs (grpcio and protobuf)."""


def parse_proxy_address(address: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:13000`` for IPv6) as ``(host, port)``.

    Raises:
        ConfigError: not ``HOST:PORT`` with a port in 1–65535 (``storage.proxy``).
    """
    text = str(address).strip()
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(
            "storage", "proxy", "expected HOST:PORT of an `autorl storage-proxy`, e.g. db-proxy:13000", address
        )
    return host, int(port)


def _require_grpc() -> None:
    try:
        import google.protobuf  # type: ignore[import-untyped]  # noqa: F401
        import grpc  # type: ignore[import-untyped]  # noqa: F401
    except ImportError as exc:
        raise RegistryError(
            f"storage.proxy: Optuna's gRPC storage proxy needs grpcio and protobuf ({exc.name} is missing): {GRPC_HINT}"
        ) from None


def open_proxy_storage(address: str, *, timeout: float | None = None) -> optuna.storages.GrpcStorageProxy:
    """A ``GrpcStorageProxy`` to the ``autorl storage-proxy`` at ``address``, once it answers.

    Raises:
        ConfigError: a malformed address.
        RegistryError: grpcio missing, or no proxy answering within ``timeout`` (default: the
            connect timeout, :func:`autorl._db.connect_timeout`).
    """
    host, port = parse_proxy_address(address)
    _require_grpc()
    import optuna

    wait = connect_timeout() if timeout is None else timeout
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        proxy = optuna.storages.GrpcStorageProxy(host=host, port=port)
    try:
        proxy.wait_server_ready(timeout=wait)
    except ConnectionError:
        proxy.close()
        raise RegistryError(
            f"storage.proxy: no storage proxy answers at {host}:{port} within {wait:g} s; start one with "
            f"`autorl storage-proxy --storage URL --port {port}`"
        ) from None
    return proxy


def serve_storage_proxy(
    url: str,
    *,
    host: str = "0.0.0.0",
    port: int = 13000,
    threads: int = 16,
    on_ready: Callable[[str], None] | None = None,
) -> None:
    """Serve the Optuna storage at ``url`` over gRPC on ``host:port`` until interrupted
    (:func:`start_storage_proxy`, then Optuna's ``wait_for_termination``).

    Raises:
        RegistryError: grpcio missing, the database cannot be opened, or the port is taken.
    """
    server = start_storage_proxy(url, host=host, port=port, threads=threads)
    if on_ready is not None:
        on_ready(f"storage proxy for {redact_url(url)} listening on {host}:{port} ({threads} threads)")
    try:
        server.wait_for_termination()
    finally:
        server.stop(grace=2.0)


def start_storage_proxy(url: str, *, host: str = "0.0.0.0", port: int = 13000, threads: int = 16) -> Any:
    """Start serving the Optuna storage at ``url`` on ``host:port``; the started ``grpc.Server``.

    The storage served is autorl's retrying ``RDBStorage`` (:func:`open_optuna_storage`) without
    Optuna's cache (see the module doc), on this process's budgeted pool
    (:func:`autorl._db.connections`): ``threads`` gRPC threads share those connections.

    Raises:
        RegistryError: grpcio missing, the database cannot be opened, or the port is taken.
    """
    from concurrent.futures import ThreadPoolExecutor

    _require_grpc()
    from optuna.storages._grpc.server import make_server  # private (Optuna 4.9.0): see the module doc

    from autorl._optuna_compat._storage import open_optuna_storage

    storage = open_optuna_storage(url)
    try:
        server = make_server(storage, host, port, ThreadPoolExecutor(max_workers=threads, thread_name_prefix="proxy"))
        server.start()
    except RuntimeError as exc:  # grpc: "Failed to bind to address …"
        raise RegistryError(f"storage proxy: cannot listen on {host}:{port} ({exc}); is the port taken?") from None
    return server
