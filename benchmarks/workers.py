"""Many workers on one study: lost or duplicated trials, CVAE trainings per key, storage errors, throughput.

    python benchmarks/workers.py [--pg-workers 16] [--sqlite-workers 4] [--trials 200] [--policy-steps 5]
                                 [--pg-admin postgresql://postgres@127.0.0.1:5432/postgres] [--skip-pg] [--skip-sqlite]

Runs ``autorl optimize SPEC --storage URL --workers N`` as a subprocess, twice: on a fresh
PostgreSQL database with ``--pg-workers`` processes, then on a fresh SQLite file with
``--sqlite-workers``. The trials are tiny (``--policy-steps`` policy steps, one evaluation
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
* trials per minute (COMPLETE+PRUNED over the wall time of the whole command, start-up included).

On 2 shared cores 16 processes are slow to start (each imports torch, d3rlpy and MuJoCo);
the PostgreSQL part takes a few minutes at the defaults.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy as sa
import yaml
from optuna.trial import TrialState

from autorl.data import collect_dataset, save_dataset, scripted_behaviours
from autorl.study import compute_report

STORAGE_ERROR = re.compile(
    # the trial loop's and the reaper's lines (Optuna #5280 and other storage errors), and autorl._db's retries
    r"storage error|database unavailable|still failing after|heartbeat not recorded",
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
        "sampler": {"name": "RandomSampler", "kwargs": {"seed": 0}},
        "pruner": {"name": "NopPruner"},
        "storage": {"artifacts": str(root / "artifacts"), "heartbeat_interval": 5, "grace_period": 60},
    }


def _run(name: str, url: str, spec: Path, workers: int, a: argparse.Namespace, root: Path) -> dict[str, Any]:
    out, err = root / f"{name}.out", root / f"{name}.err"
    cmd = [sys.executable, "-m", "autorl.cli", "optimize", str(spec), "--storage", url, "--workers", str(workers)]
    cmd += ["--json"]
    t0 = time.perf_counter()
    with out.open("w") as o, err.open("w") as e:
        rc = subprocess.run(cmd, stdout=o, stderr=e, check=False).returncode
    wall = time.perf_counter() - t0
    stderr = err.read_text()
    study = optuna.load_study(study_name="bench-workers", storage=url)
    trials = study.get_trials(deepcopy=False)
    numbers = [t.number for t in trials]
    done = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    done_numbers = {t.number for t in done}
    ledger = [r.trial_number for r in compute_report(url, "bench-workers").trials]
    drawn = [tuple(sorted(t.params.items())) for t in done]
    engine = sa.create_engine(url)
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
        "backend": name,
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
        "trials/min": round(len(done) / (wall / 60.0), 1),
        "stderr": str(err),
    }


def _print_table(rows: list[dict[str, Any]]) -> None:
    keys = [k for k in rows[0] if k != "stderr"]
    width = max(len(k) for k in keys)
    cols = [max(len(str(r[k])) for k in keys) for r in rows]
    print()
    for k in keys:
        cells = "  ".join(f"{r[k]!s:>{c}}" for r, c in zip(rows, cols, strict=True))
        print(f"{k:<{width}}  {cells}")
    for r in rows:
        print(f"{r['backend']} stderr: {r['stderr']}")
    ok = all(
        r["exit code"] == 0
        and r["lost"] == 0
        and r["duplicated"] == 0
        and r["running left"] == 0
        and r["numbers contiguous"]
        and r["complete+pruned"] >= r["target"]
        and r["trainings per key"] == ",".join(["1"] * r["cvae keys"])
        for r in rows
    )
    print("\nverdict:", "OK (no lost or duplicated trials, each key trained once)" if ok else "PROBLEMS (see above)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pg-workers", type=int, default=16)
    p.add_argument("--sqlite-workers", type=int, default=4)
    p.add_argument("--trials", type=int, default=200)
    p.add_argument("--policy-steps", type=int, default=5)
    p.add_argument("--episodes", type=int, default=40, help="episodes of the scripted dataset")
    p.add_argument("--pg-admin", default="postgresql://postgres@127.0.0.1:5432/postgres")
    p.add_argument("--skip-pg", action="store_true")
    p.add_argument("--skip-sqlite", action="store_true")
    a = p.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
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
        db = f"autorl_bench_{uuid.uuid4().hex[:10]}"
        admin = sa.create_engine(a.pg_admin, isolation_level="AUTOCOMMIT")
        with admin.connect() as conn:
            conn.execute(sa.text(f'CREATE DATABASE "{db}"'))
        url = sa.make_url(a.pg_admin).set(database=db).render_as_string(hide_password=False)
        try:
            print(f"PostgreSQL: {a.pg_workers} workers ...", flush=True)
            rows.append(_run("postgresql", url, spec, a.pg_workers, a, root))
        finally:
            with admin.connect() as conn:
                conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)'))
            admin.dispose()
    if not a.skip_sqlite:
        print(f"SQLite: {a.sqlite_workers} workers ...", flush=True)
        rows.append(_run("sqlite", f"sqlite:///{root / 'bench.db'}", spec, a.sqlite_workers, a, root))
    if rows:
        _print_table(rows)


if __name__ == "__main__":
    main()
