"""Shared fixtures: every test gets its own temp roots; tiny synthetic datasets; tiny study specs.

The study specs (on a real, small scripted FetchReach dataset) are here, not in tests/study/,
because tests/study/ and tests/cli/ (``autorl compute`` / ``report``) both use them.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from autorl.data import OfflineDataset, collect_dataset, make_synthetic_dataset, save_dataset, scripted_behaviours
from autorl.study import StudySpec, parse_spec

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _isolated_roots(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Point every default storage root at a temp dir (Minari's conftest habit)."""
    monkeypatch.setenv("AUTORL_HOME", str(tmp_path / "autorl-home"))
    # Minari's local storage, beside the test's root (not in it: bad-input tests snapshot the root)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path.parent / f"{tmp_path.name}-minari"))
    monkeypatch.chdir(tmp_path)


@pytest.fixture
def reach_dataset() -> OfflineDataset:
    return make_synthetic_dataset(task="FetchReachDense", n_episodes=8, seed=0)


@pytest.fixture
def push_dataset() -> OfflineDataset:
    return make_synthetic_dataset(task="FetchPushDense", n_episodes=8, seed=1)


def _postgres_reachable(url: str) -> str | None:
    """None when ``url`` accepts connections, else the reason."""
    import sqlalchemy as sa

    try:
        engine = sa.create_engine(url, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
        engine.dispose()
    except Exception as exc:
        return f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
    return None


@pytest.fixture
def postgres_url() -> str:
    """A fresh, empty PostgreSQL database for this test (dropped afterwards).

    Skips when no server answers on 127.0.0.1:5432 (a newcomer's laptop); fails instead when
    ``AUTORL_REQUIRE_POSTGRES=1`` (set by ``.ci/run``), so CI always runs these tests.
    """
    import uuid

    import sqlalchemy as sa

    admin = os.environ.get("AUTORL_POSTGRES_ADMIN_URL", "postgresql+psycopg2://postgres@127.0.0.1:5432/postgres")
    reason = _postgres_reachable(admin)
    if reason is not None:
        msg = f"PostgreSQL not reachable at {admin} ({reason})"
        if os.environ.get("AUTORL_REQUIRE_POSTGRES") == "1":
            pytest.fail(msg + "; AUTORL_REQUIRE_POSTGRES=1 makes this a failure")
        pytest.skip(msg)
    name = f"autorl_test_{uuid.uuid4().hex[:12]}"
    engine = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = admin.rsplit("/", 1)[0] + f"/{name}"
    yield url  # type: ignore[misc]
    with engine.connect() as conn:
        conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    engine.dispose()


# -- a private PostgreSQL cluster (fault tests: restart it, kill -9 it) ----------------------------
def _postgres_bindir() -> Path | None:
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


def _free_port() -> int:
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

    def __init__(self, bindir: Path) -> None:
        import pwd
        import shutil
        import tempfile

        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="autorl-pg-"))  # short: the socket path is limited
        self.data = self.root / "data"
        self.sock = self.root / "sock"
        self.log = self.root / "server.log"
        self.sock.mkdir()
        self.port = _free_port()
        self._as: list[str] = []
        if os.geteuid() == 0:
            user = pwd.getpwnam("postgres")
            for path in (self.root, self.sock):
                os.chown(path, user.pw_uid, user.pw_gid)
            runuser = shutil.which("runuser")
            if runuser is None:
                raise RuntimeError("running as root without runuser: cannot start PostgreSQL as postgres")
            self._as = [runuser, "-u", "postgres", "--"]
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
        opts = f"-p {self.port} -k {self.sock} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=100"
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
        import shutil

        self.stop("immediate")
        pid = self.pid
        if pid is not None:
            import signal

            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture
def private_postgres() -> Iterator[PrivateCluster]:
    """A started :class:`PrivateCluster`, always stopped and removed afterwards.

    Skips (with the reason) when the PostgreSQL server binaries are missing or cannot be run;
    fails instead under ``AUTORL_REQUIRE_POSTGRES=1``.
    """
    bindir = _postgres_bindir()
    reason = (
        None if bindir is not None else "PostgreSQL server binaries (initdb, pg_ctl) not found; set AUTORL_PG_BINDIR"
    )
    cluster: PrivateCluster | None = None
    if bindir is not None:
        try:
            cluster = PrivateCluster(bindir)
            cluster.start()
        except Exception as exc:  # e.g. no postgres user, no permission
            reason = f"cannot run a private PostgreSQL cluster from {bindir} ({str(exc).splitlines()[0]})"
            if cluster is not None:
                cluster.destroy()
                cluster = None
    if cluster is None:
        assert reason is not None
        if os.environ.get("AUTORL_REQUIRE_POSTGRES") == "1":
            pytest.fail(reason + "; AUTORL_REQUIRE_POSTGRES=1 makes this a failure")
        pytest.skip(reason)
    try:
        yield cluster
    finally:
        cluster.destroy()


# -- tiny study specs (tests/study, tests/cli) -------------------------------------------------
@pytest.fixture(scope="session")
def reach_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "reach.h5"
    ds = collect_dataset(
        task="FetchReachDense",
        behaviours=scripted_behaviours("FetchReachDense"),
        n_episodes=40,
        seed=0,
        behaviour_policy="scripted",
        workers=1,
        progress=False,
    )
    save_dataset(ds, path)
    return path


def tiny_spec_data(root: Path, dataset: Path, **overrides: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "name": "tiny",
        "task": "FetchReachDense",
        "seed": 0,
        "dataset": {"path": str(dataset)},
        "distill": {"k": 20},
        "latent": {
            "delta": {"type": "categorical", "choices": [0.05, 0.5]},
            "window": 10,
            "patience": 1,
            "alpha": 0.5,
            "max_steps": 60,
            "hidden_units": [32, 32],
        },
        "policy": {
            "actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True},
            "batch_size": 32,
            "actor_hidden_size": 32,
            "critic_hidden_size": 32,
        },
        "budget": {"policy_steps": 20, "eval_every": 10, "eval_seeds": 1, "eval_episodes": 2, "n_trials": 3},
        "evaluation": {"test_top_k": 3},  # ≤ n_trials (a spec rule)
        "sampler": {"name": "RandomSampler"},
        "pruner": {"name": "NopPruner"},
        "storage": {
            "url": f"sqlite:///{root / 'study.db'}",
            "artifacts": str(root / "artifacts"),
            "heartbeat_interval": 1,
            "grace_period": 4,
        },
    }
    data.update(overrides)
    return data


@pytest.fixture
def tiny_spec(tmp_path: Path, reach_h5: Path) -> StudySpec:
    return parse_spec(tiny_spec_data(tmp_path, reach_h5))


@pytest.fixture
def spec_data(tmp_path: Path, reach_h5: Path) -> Any:
    """``spec_data(**overrides)`` → tiny spec data rooted in this test's tmp dir."""

    def make(**overrides: Any) -> dict[str, Any]:
        return tiny_spec_data(tmp_path, reach_h5, **overrides)

    return make
