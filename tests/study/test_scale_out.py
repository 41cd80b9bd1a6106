"""README "Scaling out → Many machines", exactly as written, with one worker SIGKILLed mid-trial.

Twice: on PostgreSQL directly, and through Optuna's gRPC storage proxy (``autorl storage-proxy``
in its own process, ``--storage-proxy`` on every command; the killed worker's heartbeats, which
the proxy does not carry, went through its own short-lived connections).

A fresh PostgreSQL database; ``autorl optimize SPEC --storage postgresql://…`` in its own
process; two ``autorl worker SPEC --storage postgresql://… --artifacts DIR`` processes (the
"other machines"); one worker is killed (SIGKILL) while its trial is in policy training. The
killed trial's heartbeats stop, so another process fails it and runs its retry. At the end:
trial numbers are contiguous, nothing is RUNNING, each latent key was trained once, the ledger
holds exactly Optuna's COMPLETE+PRUNED trials, no two of them drew the same parameters (a
seeded sampler, seeds made unique per worker), and every other process exited 0 without a
traceback.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import optuna
import pytest
import sqlalchemy as sa
import yaml
from optuna.trial import TrialState

from autorl.study import compute_report
from autorl.testing import free_port

pytestmark = [pytest.mark.slow, pytest.mark.postgres]

CLI = [sys.executable, "-m", "autorl.cli"]
N_TRIALS = 6
STEP_LINE = re.compile(r"^\[w\d+\] trial (\d+): step \d+/")


class Worker:
    """An ``autorl worker`` process whose stdout is read line by line (to see which trial it runs)."""

    def __init__(self, cmd: list[str], env: dict[str, str], stderr: Path) -> None:
        self.stderr_path = stderr
        self._stderr = stderr.open("w")
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=self._stderr, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, args=(self.proc.stdout,), daemon=True)
        self._reader.start()

    def _read(self, stream: IO[str] | None) -> None:
        assert stream is not None
        for line in stream:
            self.lines.append(line.rstrip("\n"))

    def trials_in_training(self) -> list[int]:
        return [int(m.group(1)) for line in list(self.lines) if (m := STEP_LINE.match(line))]

    def finish(self, timeout: float) -> tuple[int, str, str]:
        rc = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=10)
        self._stderr.close()
        return rc, "\n".join(self.lines), self.stderr_path.read_text()


def _spec(tmp_path: Path, dataset: Path, url: str) -> Path:
    data: dict[str, Any] = {
        "name": "scale",
        "task": "FetchReachDense",
        "seed": 0,
        "dataset": {"path": str(dataset)},
        "distill": {"k": 20},
        "latent": {
            "delta": {"type": "categorical", "choices": [0.05, 0.5]},
            "window": 10,
            "patience": 1,
            "alpha": 0.5,
            "max_steps": 30,
            "hidden_units": [32, 32],
        },
        "policy": {
            "actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True},
            "batch_size": 32,
            "actor_hidden_size": 32,
            "critic_hidden_size": 32,
        },
        "budget": {"policy_steps": 300, "eval_every": 100, "eval_seeds": 1, "eval_episodes": 2, "n_trials": N_TRIALS},
        "sampler": {"name": "TPESampler", "kwargs": {"seed": 0}},
        "pruner": {"name": "NopPruner"},
        # the spec's own storage is what the first machine would use; the commands pass --storage
        "storage": {"url": url, "artifacts": str(tmp_path / "shared"), "heartbeat_interval": 1, "grace_period": 3},
    }
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _wait_for(what: str, check: Any, timeout: float, procs: list[subprocess.Popen[Any]]) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        for p in procs:
            if p.poll() is not None:
                pytest.fail(f"a process exited (rc {p.returncode}) while waiting for {what}")
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


@pytest.mark.parametrize("mode", ["direct", "proxy"])
def test_many_machines_recipe_with_a_worker_killed_mid_trial(
    mode: str, postgres_url: str, reach_h5: Path, tmp_path: Path
) -> None:
    started = time.monotonic()
    url = sa.make_url(postgres_url).set(drivername="postgresql").render_as_string(hide_password=False)
    assert url.startswith("postgresql://")  # the bare URL the README shows
    spec = _spec(tmp_path, reach_h5, url)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    shared = str(tmp_path / "shared")
    via: list[str] = []
    proxy: subprocess.Popen[str] | None = None
    if mode == "proxy":  # the proxy machine: autorl storage-proxy --storage URL --port P
        port = free_port()
        proxy_log = (tmp_path / "proxy.log").open("w")
        proxy = subprocess.Popen(
            [*CLI, "storage-proxy", "--storage", url, "--port", str(port)], env=env, stdout=proxy_log, stderr=proxy_log
        )
        _wait_for("the proxy to listen", lambda: "listening on" in (tmp_path / "proxy.log").read_text(), 120, [proxy])
        via = ["--storage-proxy", f"127.0.0.1:{port}"]
    try:
        _recipe(url, spec, env, shared, via, tmp_path, started)
    finally:
        if proxy is not None:
            proxy.terminate()
            proxy.wait(timeout=30)


def _recipe(
    url: str, spec: Path, env: dict[str, str], shared: str, via: list[str], tmp_path: Path, started: float
) -> None:
    # machine 1: start the study
    opt_out, opt_err = (tmp_path / "optimize.out").open("w"), (tmp_path / "optimize.err").open("w")
    optimize = subprocess.Popen(
        [*CLI, "optimize", str(spec), "--storage", url, *via], env=env, stdout=opt_out, stderr=opt_err
    )
    engine = sa.create_engine(url)

    def joined() -> bool:  # the study and autorl's tables exist once optimize registered itself as a worker
        try:
            with engine.connect() as conn:
                q = "SELECT count(*) FROM autorl_study_workers WHERE study_name = 'scale'"
                return bool(conn.execute(sa.text(q)).scalar_one())
        except sa.exc.DBAPIError:
            return False

    _wait_for("the study to be created", joined, 300, [optimize])

    # machines 2 and 3: join it
    worker_cmd = [*CLI, "worker", str(spec), "--storage", url, *via, "--artifacts", shared]
    workers = [Worker(worker_cmd, env, tmp_path / f"worker{i}.err") for i in range(2)]

    def training() -> tuple[Worker, int] | None:
        study = optuna.load_study(study_name="scale", storage=url)
        states = {t.number: t.state for t in study.get_trials(deepcopy=False)}
        for w in workers:
            for n in w.trials_in_training():
                if states.get(n) == TrialState.RUNNING:
                    return w, n
        return None

    victim, killed = _wait_for(
        "a worker's trial in policy training", training, 300, [optimize] + [w.proc for w in workers]
    )
    victim.proc.send_signal(signal.SIGKILL)
    victim.proc.wait(timeout=30)
    survivor = next(w for w in workers if w is not victim)

    rc, out, err = survivor.finish(timeout=600)
    assert rc == 0, err[-3000:]
    assert optimize.wait(timeout=600) == 0, (tmp_path / "optimize.err").read_text()[-3000:]
    opt_out.close()
    opt_err.close()
    for name, text in (
        ("worker stdout", out),
        ("worker stderr", err),
        ("optimize stdout", (tmp_path / "optimize.out").read_text()),
        ("optimize stderr", (tmp_path / "optimize.err").read_text()),
    ):
        assert "Traceback" not in text, f"{name}:\n{text[-3000:]}"

    study = optuna.load_study(study_name="scale", storage=url)
    trials = study.get_trials()
    assert [t.number for t in trials] == list(range(len(trials))), "contiguous trial numbers"
    assert not [t.number for t in trials if t.state == TrialState.RUNNING], "nothing left RUNNING"
    assert trials[killed].state == TrialState.FAIL
    retry = optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number
    retries = [t for t in trials if retry(t) == killed]
    assert len(retries) == 1 and retries[0].state in (TrialState.COMPLETE, TrialState.PRUNED)
    assert retries[0].params == trials[killed].params
    done = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert N_TRIALS <= len(done) <= N_TRIALS + 2  # the two other processes may each finish one more
    assert len({tuple(sorted(t.params.items())) for t in done}) == len(done), "no parameters drawn twice"

    report = compute_report(url, "scale")
    assert sorted(r.trial_number for r in report.trials) == [t.number for t in done], "ledger = COMPLETE+PRUNED"
    keys = {t.user_attrs["cvae_key"] for t in done}
    with engine.connect() as conn:
        artifacts = conn.execute(sa.text("SELECT key, status, generation FROM autorl_cvae_artifacts")).all()
        trainings = dict(
            conn.execute(sa.text("SELECT key, count(*) FROM autorl_cvae_uses WHERE NOT reused GROUP BY key")).all()
        )
        numbers = [r[0] for r in conn.execute(sa.text("SELECT worker FROM autorl_study_workers ORDER BY worker"))]
    engine.dispose()
    assert {k for k, s, _g in artifacts if s == "ready"} == keys
    assert all(g == 1 for _k, _s, g in artifacts), "no build was taken over"
    assert trainings == dict.fromkeys(keys, 1), "each latent key trained exactly once"
    assert numbers == [1, 2, 3]  # optimize and the two workers, each with its own sampler seed
    print(f"scale-out recipe: {time.monotonic() - started:.0f} s wall")
