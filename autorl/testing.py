"""Throw-away servers for autorl's tests and benchmarks: a private PostgreSQL cluster, PgBouncer, the gRPC storage proxy.

Like ``optuna.testing``: not part of a study's pipeline, public so that ``tests/`` and
``benchmarks/`` start the same servers the same way. Each one runs from this machine's own
binaries (Debian's ``postgresql`` and ``pgbouncer`` packages; as root, as the ``postgres``
user) on a free port, and is stopped and removed by ``destroy()`` / ``stop()``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["PgBouncer", "PrivateCluster", "StorageProxy", "free_port", "postgres_bindir"]


# -- a private PostgreSQL cluster (fault tests: restart it, kill -9 it) ----------------------------
def postgres_bindir() -> Path | None:
    """Where initdb/pg_ctl live: ``AUTORL_PG_BINDIR``, else the newest /usr/lib/postgresql/*/bin."""
    import glob

    explicit = os.environ.get("AUTORL_PG_BINDIR")
    candidates = [Path(explicit)] if explicit else []
    candidates += sorted(
        (Path(p) for p in glob.glob("/usr/lib/postgresql/*/bin")),
        key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0,
        reverse=True,
    )
    for d in candidates:
        if (d / "initdb").exists() and (d / "pg_ctl").exists():
            return d
    return None


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if len(fields) > 1 and fields[1] == str(pid):
            out.append(int(stat.parent.name))
    return out


class PrivateCluster:
    """A throw-away PostgreSQL cluster of this test alone, on its own port (trust auth).

    ``start()``/``stop()``/``restart()`` (``pg_ctl``, fast shutdown), ``kill9()`` (SIGKILL the
    postmaster, as a crash would), ``create_database(name)`` → URL. As root, the server runs
    as the ``postgres`` user (initdb refuses root).
    """

    def __init__(self, bindir: Path, *, max_connections: int = 100) -> None:
        import pwd
        import tempfile

        self.bindir = bindir
        self.max_connections = max_connections
        self.root = Path(tempfile.mkdtemp(prefix="autorl-pg-"))  # short: the socket path is limited
        self.data = self.root / "data"
        self.sock = self.root / "sock"
        self.log = self.root / "server.log"
        self.sock.mkdir()
        self.port = free_port()
        self._as = _as_postgres()
        if os.geteuid() == 0:
            user = pwd.getpwnam("postgres")
            for path in (self.root, self.sock):
                os.chown(path, user.pw_uid, user.pw_gid)
        self._run("initdb", "-D", str(self.data), "-A", "trust", "-U", "postgres", "--no-sync", "-E", "UTF8")
        self.admin_url = f"postgresql+psycopg2://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, tool: str, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        cmd = [*self._as, str(self.bindir / tool), *args]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if check and res.returncode != 0:
            raise RuntimeError(f"{tool} failed ({res.returncode}): {res.stderr.strip()[-2000:]}\n{self.log_tail()}")
        return res

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    @property
    def pid(self) -> int | None:
        """The postmaster's pid (first line of postmaster.pid), None when not running."""
        try:
            return int((self.data / "postmaster.pid").read_text().splitlines()[0])
        except (OSError, ValueError, IndexError):
            return None

    def start(self, *, attempts: int = 75) -> None:
        opts = f"-p {self.port} -k {self.sock} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections={self.max_connections}"
        for i in range(attempts):  # after kill -9 the old backends may hold shared memory a moment
            res = self._run("pg_ctl", "-D", str(self.data), "-o", opts, "-l", str(self.log), "-w", "start", check=False)
            if res.returncode == 0:
                return
            if i + 1 == attempts:
                raise RuntimeError(f"pg_ctl start failed: {res.stderr.strip()}\n{self.log_tail()}")
            time.sleep(0.2)

    def stop(self, mode: str = "fast") -> None:
        self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "stop", check=False)

    def restart(self) -> None:
        self.stop()
        self.start()

    def kill9(self) -> None:
        """SIGKILL the postmaster (its backends notice and exit); ``start()`` recovers the cluster.

        Returns once the postmaster and its children are gone (reaped), so that a ``start()``
        finds neither a live lock file nor shared memory in use.
        """
        import signal

        pid = self.pid
        if pid is None:
            return
        pids = [pid, *_children(pid)]
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(Path(f"/proc/{p}").exists() for p in pids):
            time.sleep(0.05)

    def create_database(self, name: str) -> str:
        import sqlalchemy as sa

        engine = sa.create_engine(self.admin_url, isolation_level="AUTOCOMMIT")
        try:
            with engine.connect() as conn:
                conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
        finally:
            engine.dispose()
        return self.admin_url.rsplit("/", 1)[0] + f"/{name}"

    def destroy(self) -> None:
        self.stop("immediate")
        pid = self.pid
        if pid is not None:
            import signal

            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(self.root, ignore_errors=True)


def _as_postgres() -> list[str]:
    """``runuser -u postgres --`` as root (PostgreSQL's tools and PgBouncer refuse root), else nothing."""
    if os.geteuid() != 0:
        return []
    runuser = shutil.which("runuser")
    if runuser is None:
        raise RuntimeError("running as root without runuser: cannot start the server as postgres")
    return [runuser, "-u", "postgres", "--"]


def _terminate(proc: subprocess.Popen[bytes], grace: float = 15.0) -> None:
    """SIGTERM ``proc`` and wait; SIGKILL it if it has not ended within ``grace`` seconds."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


class PgBouncer:
    """PgBouncer (Debian's ``pgbouncer``) in front of a PostgreSQL server, on its own port.

    ``pool_mode`` transaction by default: a server connection serves one transaction of a client at
    a time, so session state (prepared statements, advisory locks, ``SET``) does not last.
    ``url(database)`` is the client URL; ``stop()`` ends it and removes its folder.
    """

    def __init__(
        self,
        server_host: str,
        server_port: int,
        *,
        pool_mode: str = "transaction",
        pool_size: int = 20,
        max_client_conn: int = 2000,
        binary: str | None = None,
    ) -> None:
        import pwd
        import tempfile

        exe = binary or shutil.which("pgbouncer") or "/usr/sbin/pgbouncer"
        if not Path(exe).exists():
            raise FileNotFoundError("pgbouncer not found (Debian: apt-get install pgbouncer)")
        self.root = Path(tempfile.mkdtemp(prefix="autorl-pgb-"))
        self.port = free_port()
        self.pool_size = pool_size
        (self.root / "users.txt").write_text('"postgres" ""\n')
        (self.root / "pgbouncer.ini").write_text(
            "[databases]\n"
            f"* = host={server_host} port={server_port}\n"
            "[pgbouncer]\n"
            f"listen_addr = 127.0.0.1\nlisten_port = {self.port}\nunix_socket_dir =\n"
            f"auth_type = trust\nauth_file = {self.root / 'users.txt'}\n"
            f"pool_mode = {pool_mode}\ndefault_pool_size = {pool_size}\nmax_client_conn = {max_client_conn}\n"
            f"logfile = {self.root / 'pgbouncer.log'}\npidfile = {self.root / 'pgbouncer.pid'}\n"
            "ignore_startup_parameters = extra_float_digits,options\n"
        )
        if os.geteuid() == 0:
            user = pwd.getpwnam("postgres")
            for path in (self.root, *self.root.iterdir()):
                os.chown(path, user.pw_uid, user.pw_gid)
        self.proc = subprocess.Popen(
            [*_as_postgres(), exe, str(self.root / "pgbouncer.ini")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        self._wait_listening()

    def _wait_listening(self, timeout: float = 20.0) -> None:
        import socket

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
                raise RuntimeError(
                    f"pgbouncer exited ({self.proc.returncode}): {err.strip()[-1000:]} {self.log_tail()}"
                )
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                return
            time.sleep(0.1)
        raise RuntimeError(f"pgbouncer did not listen on {self.port} within {timeout:g} s: {self.log_tail()}")

    def url(self, database: str, *, driver: str = "postgresql") -> str:
        return f"{driver}://postgres@127.0.0.1:{self.port}/{database}"

    def log_tail(self, n: int = 2000) -> str:
        try:
            return (self.root / "pgbouncer.log").read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stop(self) -> None:
        _terminate(self.proc)
        shutil.rmtree(self.root, ignore_errors=True)


class StorageProxy:
    """``autorl storage-proxy --storage URL --port P`` in its own process; ``address`` is ``127.0.0.1:P``."""

    def __init__(self, storage: str, *, connections: int = 4, threads: int = 16, timeout: float = 120.0) -> None:
        import tempfile

        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.log = Path(tempfile.mkstemp(prefix="autorl-proxy-", suffix=".log")[1])
        cmd = [sys.executable, "-m", "autorl.cli", "storage-proxy", "--storage", storage, "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--connections", str(connections), "--threads", str(threads)]
        self._out = self.log.open("w")
        self.proc = subprocess.Popen(
            cmd, stdout=self._out, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"}
        )
        deadline = time.monotonic() + timeout
        while "listening on" not in self.log.read_text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the storage proxy did not start: {self.log.read_text()[-2000:]}")
            time.sleep(0.1)

    def stop(self) -> None:
        _terminate(self.proc)
        self._out.close()
