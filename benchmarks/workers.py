"""Many workers on one study: lost or duplicated trials, CVAE trainings per key, storage errors, connections, throughput.

    python benchmarks/workers.py [--pg-workers 16] [--modes direct,proxy,pgbouncer] [--sqlite-workers 4]
                                 [--trials 200] [--policy-steps 5] [--connections 2] [--proxy-connections 4]
                                 [--pg-admin postgresql://postgres@127.0.0.1:5432/postgres | --private-cluster 30]
                                 [--skip-pg] [--skip-sqlite]

Runs ``autorl optimize SPEC --storage URL --workers N`` as a subprocess: on a fresh PostgreSQL
database with ``--pg-workers`` processes, once per mode (``direct``: every worker on the server;
``proxy``: through one ``autorl storage-proxy`` process holding ``--proxy-connections``, ``--storage-proxy``;
``pgbouncer``: through a PgBouncer in transaction pooling mode), then on a fresh SQLite file with
``--sqlite-workers``. ``--private-cluster MAX`` runs the PostgreSQL modes on a throw-away cluster
with ``max_connections`` MAX instead of ``--pg-admin``'s server. The trials are tiny (``--policy-steps`` policy steps, one evaluation
episode) and share 3 latent keys (a categorical δ with 3 choices), so the run measures the
coordination, not the learning. Afterwards it compares, per backend:

* Optuna's trials (numbers contiguous and unique, none left RUNNING, COMPLETE+PRUNED ≥ the
  target) with the ledger's rows (one per COMPLETE+PRUNED trial, none for any other): a trial
  done without a ledger row, or a row without a done trial, is *lost*; a number twice or the
  same parameters drawn twice (the sampler is seeded; workers' seeds are made unique) is
  *duplicated*;
* CVAE trainings per key (non-reused uses in the registry; each must be 1) and builds taken over;
* storage errors: the lines workers print about them on stderr (``storage error …; retrying``
  from the trial loop, i.e. Optuna #5280, and from the reaper; ``database unavailable …
  retrying`` / ``still failing`` / ``heartbeat not recorded`` from :mod:`autorl._db`'s retries),
  tracebacks, FAILed trials;
* the peak number of connections to the study's database (``pg_stat_activity``, sampled every
  0.1 s: in all, and the most one autorl process held, by ``application_name``), and the peak
  memory in use on the machine (``MemTotal − MemAvailable``, above what was in use before);
* trials per minute (COMPLETE+PRUNED over the wall time of the whole command, start-up included).

The verdict is FAIL on a non-zero exit, a lost, duplicated or left-RUNNING trial, a FAILed trial,
a traceback, a storage error line, or a key trained more than once.

On 2 shared cores 16 processes are slow to start (each imports torch, d3rlpy and MuJoCo);
the PostgreSQL part takes a few minutes at the defaults.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy as sa
import yaml
from optuna.trial import TrialState

from autorl.data import collect_dataset, save_dataset, scripted_behaviours
from autorl.study import compute_report
from autorl.testing import PgBouncer, PrivateCluster, StorageProxy, postgres_bindir

STORAGE_ERROR = re.compile(
    # the trial loop's and the reaper's lines (Optuna #5280 and other storage errors), autorl._db's
    # retries, a worker's one-line exit, and the server refusing clients
    r"storage error|database unavailable|still failing after|heartbeat not recorded|error:|too many clients",
    re.IGNORECASE,
)


def _spec(root: Path, dataset: Path, a: argparse.Namespace) -> dict[str, Any]:
    return {
        "name": "bench-workers",
        "task": "FetchReachDense",
        "seed": 0,
        "dataset": {"path": str(dataset)},
        "distill": {"k": 20},
        "latent": {
            "delta": {"type": "categorical", "choices": [0.05, 0.2, 0.5]},  # 3 latent keys
            "window": 10,
            "patience": 1,
            "alpha": 0.5,
            "max_steps": 30,
            "hidden_units": [16, 16],
        },
        "policy": {
            "actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True},
            "batch_size": 16,
            "actor_hidden_size": 16,
            "critic_hidden_size": 16,
        },
        "budget": {
            "policy_steps": a.policy_steps,
            "eval_every": a.policy_steps,
            "eval_seeds": 1,
            "eval_episodes": 1,
            "n_trials": a.trials,
        },
        "evaluation": {"test_top_k": min(5, a.trials)},
        "sampler": {"name": "RandomSampler", "kwargs": {"seed": 0}},
        "pruner": {"name": "NopPruner"},
        "storage": {
            "artifacts": str(root / "artifacts"),
            "heartbeat_interval": 5,
            "grace_period": 60,
            "connections": a.connections,
        },
    }


def _memory_used() -> int:
    """Bytes in use on the machine: MemTotal − MemAvailable (/proc/meminfo)."""
    info = {}
    for line in Path("/proc/meminfo").read_text().splitlines():
        key, _, rest = line.partition(":")
        info[key] = int(rest.split()[0]) * 1024
    return info["MemTotal"] - info["MemAvailable"]


class _Monitor:
    """Samples ``pg_stat_activity`` (connections to ``database``) and the machine's memory every 0.1 s."""

    def __init__(self, admin_url: str | None, database: str | None, *, exclude: tuple[int, ...] = ()) -> None:
        self.peak_total = 0
        self.peak_excluded = 0
        self._exclude = {f"autorl pid {pid}" for pid in exclude}
        self.peak_per_process = 0
        self.base_memory = _memory_used()
        self.peak_memory = 0
        self._stop = threading.Event()
        self._engine = None if admin_url is None else sa.create_engine(admin_url, poolclass=sa.pool.NullPool)
        self._database = database
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _sample(self, conn: Any) -> None:
        rows = conn.execute(
            sa.text(
                "SELECT application_name, count(*) FROM pg_stat_activity "
                "WHERE datname = :db AND pid <> pg_backend_pid() GROUP BY application_name"
            ),
            {"db": self._database},
        ).all()
        self.peak_total = max(self.peak_total, sum(int(n) for _a, n in rows))
        own = [int(n) for app, n in rows if str(app).startswith("autorl pid ") and app not in self._exclude]
        self.peak_per_process = max([self.peak_per_process, *own])
        self.peak_excluded = max(self.peak_excluded, sum(int(n) for app, n in rows if app in self._exclude))

    def _loop(self) -> None:
        conn = None
        while not self._stop.wait(0.1):
            self.peak_memory = max(self.peak_memory, _memory_used() - self.base_memory)
            if self._engine is None:
                continue
            try:
                if conn is None:
                    conn = self._engine.connect()
                self._sample(conn)
                conn.rollback()
            except sa.exc.DBAPIError:  # the server refused the monitor too: try again next sample
                with contextlib.suppress(Exception):
                    if conn is not None:
                        conn.close()
                conn = None
        if conn is not None:
            conn.close()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        if self._engine is not None:
            self._engine.dispose()


def _run(
    name: str,
    url: str,
    spec: Path,
    workers: int,
    a: argparse.Namespace,
    root: Path,
    *,
    monitor_url: str | None = None,
    database: str | None = None,
    proxy: str | None = None,
    exclude: tuple[int, ...] = (),
    per_process: bool = True,
) -> dict[str, Any]:
    out, err = root / f"{name}.out", root / f"{name}.err"
    cmd = [sys.executable, "-m", "autorl.cli", "optimize", str(spec), "--storage", url, "--workers", str(workers)]
    cmd += ["--json"] + (["--storage-proxy", proxy] if proxy else [])
    monitor = _Monitor(monitor_url, database, exclude=exclude)
    t0 = time.perf_counter()
    with out.open("w") as o, err.open("w") as e:
        rc = subprocess.run(cmd, stdout=o, stderr=e, check=False).returncode
    wall = time.perf_counter() - t0
    monitor.stop()
    stderr = err.read_text()
    try:
        study = optuna.load_study(study_name="bench-workers", storage=url)
    except KeyError:
        raise SystemExit(
            f"{name}: `autorl optimize` exited {rc} without creating the study:\n{stderr[-2000:]}"
        ) from None
    trials = study.get_trials(deepcopy=False)
    numbers = [t.number for t in trials]
    done = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    done_numbers = {t.number for t in done}
    ledger = [r.trial_number for r in compute_report(url, "bench-workers").trials]
    drawn = [tuple(sorted(t.params.items())) for t in done]
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    with engine.connect() as conn:
        trained = dict(
            conn.execute(sa.text("SELECT key, count(*) FROM autorl_cvae_uses WHERE NOT reused GROUP BY key")).all()
        )
        taken_over = conn.execute(sa.text("SELECT count(*) FROM autorl_cvae_artifacts WHERE generation > 1")).scalar()
        n_workers = conn.execute(sa.text("SELECT count(*) FROM autorl_study_workers")).scalar()
    engine.dispose()
    lost = len(done_numbers - set(ledger)) + len(set(ledger) - done_numbers)
    duplicated = (len(numbers) - len(set(numbers))) + (len(ledger) - len(set(ledger))) + (len(drawn) - len(set(drawn)))
    return {
        "mode": name,
        "workers": workers,
        "exit code": rc,
        "wall s": round(wall, 1),
        "trials (all)": len(trials),
        "complete+pruned": len(done),
        "target": a.trials,
        "numbers contiguous": numbers == list(range(len(trials))),
        "running left": sum(1 for t in trials if t.state == TrialState.RUNNING),
        "waiting left": sum(1 for t in trials if t.state == TrialState.WAITING),
        "failed trials": sum(1 for t in trials if t.state == TrialState.FAIL),
        "lost": lost,
        "duplicated": duplicated,
        "ledger rows": len(ledger),
        "cvae keys": len(trained),
        "trainings per key": ",".join(str(v) for _k, v in sorted(trained.items())) or "-",
        "builds taken over": taken_over,
        "workers registered": n_workers,
        "storage error lines": sum(1 for line in stderr.splitlines() if STORAGE_ERROR.search(line)),
        "tracebacks": stderr.count("Traceback"),
        "peak connections (db)": monitor.peak_total if monitor_url else "-",
        # through PgBouncer the server's connections are PgBouncer's, shared by every client
        "peak per process": monitor.peak_per_process if monitor_url and per_process else "-",
        "peak of the proxies": monitor.peak_excluded if exclude else "-",
        "peak memory GB": round(monitor.peak_memory / 2**30, 2),
        "trials/min": round(len(done) / (wall / 60.0), 1),
        "stderr": str(err),
    }


def _ok(r: dict[str, Any]) -> bool:
    return bool(
        r["exit code"] == 0
        and r["lost"] == 0
        and r["duplicated"] == 0
        and r["running left"] == 0
        and r["failed trials"] == 0
        and r["tracebacks"] == 0
        and r["storage error lines"] == 0
        and r["numbers contiguous"]
        and r["complete+pruned"] >= r["target"]
        and r["trainings per key"] == ",".join(["1"] * r["cvae keys"])
    )


def _print_table(rows: list[dict[str, Any]]) -> bool:
    keys = [k for k in rows[0] if k != "stderr"]
    width = max(len(k) for k in keys)
    cols = [max(len(str(r[k])) for k in [*keys, "mode"]) for r in rows]
    print()
    for k in keys:
        cells = "  ".join(f"{r[k]!s:>{c}}" for r, c in zip(rows, cols, strict=True))
        print(f"{k:<{width}}  {cells}")
    print(
        f"{'verdict':<{width}}  "
        + "  ".join(f"{'OK' if _ok(r) else 'FAIL':>{c}}" for r, c in zip(rows, cols, strict=True))
    )
    for r in rows:
        print(f"{r['mode']} stderr: {r['stderr']}")
    ok = all(_ok(r) for r in rows)
    print(
        "\nverdict:",
        "OK (no lost, duplicated or failed trials, no tracebacks or storage errors, each key trained once)"
        if ok
        else "FAIL (see the rows above)",
    )
    return ok


@contextlib.contextmanager
def _database(admin_url: str) -> Iterator[str]:
    db = f"autorl_bench_{uuid.uuid4().hex[:10]}"
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{db}"'))
    try:
        yield db
    finally:
        with admin.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)'))
        admin.dispose()


def _pg_mode(mode: str, admin_url: str, spec: Path, a: argparse.Namespace, root: Path) -> dict[str, Any]:
    with _database(admin_url) as db:
        url = sa.make_url(admin_url).set(database=db, drivername="postgresql").render_as_string(hide_password=False)
        print(f"PostgreSQL ({mode}): {a.pg_workers} workers ...", flush=True)
        if mode == "direct":
            return _run(mode, url, spec, a.pg_workers, a, root, monitor_url=admin_url, database=db)
        if mode == "pgbouncer":
            server = sa.make_url(admin_url)
            bouncer = PgBouncer(server.host or "127.0.0.1", server.port or 5432, pool_size=a.pgbouncer_pool)
            try:
                return _run(
                    mode, bouncer.url(db), spec, a.pg_workers, a, root, monitor_url=admin_url, database=db,
                    per_process=False,
                )  # fmt: skip
            finally:
                bouncer.stop()
        if mode == "proxy":
            proxies = [StorageProxy(url, connections=a.proxy_connections)]
            try:
                row = _run(
                    mode, url, spec, a.pg_workers, a, root, monitor_url=admin_url, database=db,
                    proxy=proxies[0].address, exclude=tuple(p.proc.pid for p in proxies),
                )  # fmt: skip
            finally:
                for p in proxies:
                    p.stop()
            return row
        raise SystemExit(f"--modes: unknown mode {mode!r} (direct, proxy, pgbouncer)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pg-workers", type=int, default=16)
    p.add_argument("--modes", default="direct,proxy,pgbouncer", help="PostgreSQL modes, comma-separated")
    p.add_argument("--sqlite-workers", type=int, default=4)
    p.add_argument("--trials", type=int, default=200)
    p.add_argument("--policy-steps", type=int, default=5)
    p.add_argument("--connections", type=int, default=2, help="storage.connections: per process, at most")
    p.add_argument("--proxy-connections", type=int, default=4, help="database connections of each proxy")
    p.add_argument("--pgbouncer-pool", type=int, default=20, help="PgBouncer's default_pool_size")
    p.add_argument("--episodes", type=int, default=40, help="episodes of the scripted dataset")
    p.add_argument("--pg-admin", default="postgresql://postgres@127.0.0.1:5432/postgres")
    p.add_argument("--private-cluster", type=int, metavar="MAX_CONNECTIONS", help="a throw-away cluster instead")
    p.add_argument("--skip-pg", action="store_true")
    p.add_argument("--skip-sqlite", action="store_true")
    a = p.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    flags = next((line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")), "")
    simd = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f" {f}" in flags]
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, CPU flags {simd}, "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    root = Path(tempfile.mkdtemp(prefix="autorl-bench-workers-"))
    dataset = root / "reach.h5"
    behaviours = scripted_behaviours("FetchReachDense")
    ds = collect_dataset(
        task="FetchReachDense",
        behaviours=behaviours,
        n_episodes=a.episodes,
        seed=0,
        behaviour_policy="scripted",
        workers=1,
        progress=False,
    )
    save_dataset(ds, dataset)
    spec = root / "spec.yaml"
    spec.write_text(yaml.safe_dump(_spec(root, dataset, a)))
    print(f"workers benchmark in {root}: {a.trials} trials of {a.policy_steps} policy steps, 3 latent keys")
    rows = []
    if not a.skip_pg:
        cluster = None
        admin_url = a.pg_admin
        if a.private_cluster is not None:
            bindir = postgres_bindir()
            if bindir is None:
                raise SystemExit("--private-cluster: PostgreSQL server binaries not found (set AUTORL_PG_BINDIR)")
            cluster = PrivateCluster(bindir, max_connections=a.private_cluster)
            cluster.start()
            admin_url = cluster.admin_url.replace("postgresql+psycopg2://", "postgresql://")
        admin = sa.create_engine(admin_url, poolclass=sa.pool.NullPool)
        with admin.connect() as conn:
            max_conn = conn.execute(sa.text("SHOW max_connections")).scalar()
        admin.dispose()
        print(f"PostgreSQL {sa.make_url(admin_url).host}:{sa.make_url(admin_url).port}: max_connections {max_conn}")
        try:
            for mode in [m.strip() for m in a.modes.split(",") if m.strip()]:
                rows.append(_pg_mode(mode, admin_url, spec, a, root))
        finally:
            if cluster is not None:
                cluster.destroy()
    if not a.skip_sqlite:
        print(f"SQLite: {a.sqlite_workers} workers ...", flush=True)
        rows.append(_run("sqlite", f"sqlite:///{root / 'bench.db'}", spec, a.sqlite_workers, a, root))
    if rows and not _print_table(rows):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
