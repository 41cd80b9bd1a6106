"""Bad input is found early, reported in one line, and writes nothing.

One table: each case builds its input (a spec, a dataset, a folder) under the test's temp
root, runs one ``autorl`` command in-process (Typer's CliRunner), and checks that it printed
exactly one line, ``error: …`` with the expected words, on stderr, exited 2 without a
traceback, and left every file under the root as it was (no database, dataset, artifact,
cache or output file appeared or changed).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from autorl.cli import app

PG_NOBODY = "postgresql://nobody@127.0.0.1:1/x"


@dataclass
class World:
    """The inputs of one case, all under ``root`` (the test's temp dir and cwd)."""

    root: Path
    good: dict[str, Any]  # a valid tiny study spec's data (its dataset outside the root)
    reach: Path  # a valid FetchReach dataset outside the root

    def spec(self, name: str = "spec.yaml", **changes: Any) -> str:
        data = {**self.good, **changes}
        path = self.root / name
        path.write_text(yaml.safe_dump(data))
        return str(path)

    def storage(self, **changes: Any) -> str:
        return self.spec(storage={**self.good["storage"], **changes})

    def text(self, content: str | bytes, name: str = "spec.yaml") -> str:
        path = self.root / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
        return str(path)

    def copy(self, name: str = "reach.h5") -> Path:
        path = self.root / name
        shutil.copy(self.reach, path)
        return path

    def dataset(self, edit: Callable[[h5py.File], None]) -> Path:
        path = self.copy("bad.h5")
        with h5py.File(path, "r+") as h5:
            edit(h5)
        return path

    def with_dataset(self, edit: Callable[[h5py.File], None]) -> str:
        return self.spec(dataset={"path": str(self.dataset(edit))})

    def file(self, name: str = "afile") -> Path:
        path = self.root / name
        path.write_text("not a folder\n")
        return path


def _replace(name: str, value: Any) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        del h5[name]
        h5.create_dataset(name, data=value)

    return edit


def _group(name: str) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        del h5[name]
        h5.create_group(name).create_dataset("x", data=np.zeros(3))

    return edit


def _layout(layout: Any) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        import json

        meta = json.loads(str(h5.attrs["autorl_metadata"]))
        meta["layout"] = layout
        h5.attrs["autorl_metadata"] = json.dumps(meta)

    return edit


def _behaviour(value: int) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        arr = np.asarray(h5["autorl/episode_behaviour"][()]).astype(np.int64)
        arr[2] = value
        del h5["autorl/episode_behaviour"]
        h5.create_dataset("autorl/episode_behaviour", data=arr)

    return edit


def _not_hdf5(w: World) -> list[str]:
    path = w.root / "notes.h5"
    path.write_text("this is not HDF5\n")
    return ["optimize", w.spec(dataset={"path": str(path)})]


def _collectable(w: World) -> dict[str, Any]:
    """A dataset section whose file is missing but may be collected (it must not be, on bad input)."""
    return {"path": str(w.root / "data" / "collected.h5"), "collect": {"episodes": 2, "workers": 1}}


def _distill(w: World, out: str) -> list[str]:
    src = w.copy()
    return ["distill", str(src), "--k", "4", "--out", out.format(src=src, root=w.root), "--no-progress"]


_REACH_DDPG = str(Path(__file__).resolve().parents[2] / "studies" / "reproduce-reach-ddpg.yaml")
_REACH_AGENTS = str(Path(__file__).resolve().parents[2] / "studies" / "agents" / "FetchReachDense-ddpg")


def _reproduce_onto_its_spec(w: World) -> list[str]:
    spec = w.text("reproduce: {}\n", name="repro.yaml")
    return ["reproduce", spec, "--out", spec]


def _d3rlpy_file(w: World) -> str:
    """The valid FetchReach data as a d3rlpy MDPDataset file inside the root (an input, written before the snapshot)."""
    from autorl.data import load_dataset

    path = w.root / "reach-d3rlpy.h5"
    load_dataset(w.reach).to_d3rlpy().dump(str(path))
    return str(path)


def _fqe(w: World, holdout: float) -> str:
    return w.spec(objective={"kind": "fqe", "holdout": holdout}, evaluation=None)


Case = tuple[str, Callable[[World], list[str]], str]

CASES: list[Case] = [
    # -- the spec file -------------------------------------------------------------------------
    ("dup-top", lambda w: ["optimize", w.text("name: a\ntask: FetchReachDense\nname: b\n")], "spec.yaml: line 3: duplicate key 'name' at the top level"),
    ("dup-nested", lambda w: ["optimize", w.text("name: a\nlatent:\n  delta: 0.1\n  window: 5\n  delta: 0.2\n")], "spec.yaml: line 5: duplicate key 'delta' in latent"),
    ("dup-deep", lambda w: ["optimize", w.text("policy:\n  actor_learning_rate: {type: float, low: 0.1, low: 0.2}\n")], "line 2: duplicate key 'low' in policy.actor_learning_rate"),
    ("dup-worker", lambda w: ["worker", w.text("storage:\n  url: x\n  url: y\n"), "--storage", "sqlite:///w.db"], "line 3: duplicate key 'url' in storage"),
    ("non-utf8", lambda w: ["optimize", w.text("name: caf\xe9\n".encode("latin-1"))], "spec.yaml: not UTF-8 text (byte 0xe9 at offset 9)"),
    ("bad-yaml", lambda w: ["optimize", w.text("name: [unclosed\n")], "spec.yaml: not valid YAML"),
    ("not-a-mapping", lambda w: ["optimize", w.text("- a\n- b\n")], "a study spec must be a mapping, got list"),
    ("empty-spec", lambda w: ["optimize", w.text("")], "a study spec must be a mapping, got NoneType"),
    ("unknown-key", lambda w: ["optimize", w.spec(latnt={})], "latnt: unknown key"),
    ("bad-value", lambda w: ["optimize", w.spec(latent={**w.good["latent"], "delta": 3.0})], "latent.delta: must be in [0, 1), got 3.0"),
    ("missing-spec", lambda w: ["optimize", str(w.root / "nope.yaml")], "nope.yaml: no such study spec"),
    ("unknown-sampler", lambda w: ["optimize", w.spec(sampler={"name": "Nope"})], "sampler.name: unknown Optuna sampler 'Nope'"),
    # -- rules that span sections: a spec that cannot finish is refused before it runs ----------
    ("test-top-k-over-kept", lambda w: ["optimize", w.spec(storage={**w.good["storage"], "keep_policies": "top-k", "keep_top_k": 2})], "evaluation.test_top_k: 3 trials are tested on held-out seeds, but storage.keep_top_k: 2"),
    ("test-top-k-nothing-kept", lambda w: ["optimize", w.spec(storage={**w.good["storage"], "keep_policies": "none"})], "but storage.keep_policies: none keeps no policy"),
    ("test-top-k-over-n-trials", lambda w: ["optimize", w.spec(evaluation={"test_top_k": 5})], "evaluation.test_top_k: 5 trials are tested on held-out seeds, but budget.n_trials: 3"),
    ("connect-timeout-0", lambda w: ["optimize", w.storage(connect_timeout=0)], "storage.connect_timeout: Input should be greater than 0"),
    # -- counts ------------------------------------------------------------------------------
    ("n-trials-0", lambda w: ["optimize", w.spec(), "--n-trials", "0"], "n_trials (--n-trials): must be an integer ≥ 1, got 0"),
    ("n-trials-negative", lambda w: ["optimize", w.spec(), "--n-trials", "-5"], "n_trials (--n-trials): must be an integer ≥ 1, got -5"),
    ("workers-0", lambda w: ["optimize", w.spec(), "--workers", "0"], "workers (--workers): must be an integer from 1 to 64, got 0"),
    ("workers-65", lambda w: ["optimize", w.spec(), "--workers", "65"], "workers (--workers): must be an integer from 1 to 64, got 65"),
    ("workers-negative", lambda w: ["optimize", w.spec(), "--workers", "-1"], "got -1"),
    ("threads-0", lambda w: ["optimize", w.spec(), "--threads", "0"], "budget.threads: expected an integer from 1 to 1024, or auto (got 0)"),
    ("threads-word", lambda w: ["optimize", w.spec(), "--threads", "many"], "--threads many: expected an integer ≥ 1 or auto"),
    ("threads-in-spec", lambda w: ["optimize", w.spec(budget={"threads": 2.5})], "budget.threads: expected an integer from 1 to 1024, or auto (got 2.5)"),
    ("reproducible-workers", lambda w: ["optimize", w.spec(), "--reproducible", "--workers", "2"], "budget.reproducible: a reproducible study runs one worker; drop --workers 2"),
    ("worker-n-trials-0", lambda w: ["worker", w.spec(), "--storage", "sqlite:///w.db", "--n-trials", "0"], "n_trials (--n-trials): must be an integer ≥ 1, got 0"),
    # -- the storage (checked before any data is collected or CVAE trained) -----------------
    ("pg-unreachable", lambda w: ["optimize", w.spec(), "--storage", PG_NOBODY], f"storage: cannot open {PG_NOBODY}: connection failed"),
    ("bad-scheme", lambda w: ["optimize", w.spec(), "--storage", "foo://x"], "storage: cannot open foo://x (Can't load plugin"),
    ("not-a-url", lambda w: ["optimize", w.spec(), "--storage", "not a url"], "storage: 'not a url' is not a SQLAlchemy URL"),
    ("sqlite-in-memory", lambda w: ["optimize", w.storage(url="sqlite://")], "storage: in-memory SQLite cannot be shared"),
    ("sqlite-unwritable", lambda w: ["optimize", w.spec(), "--storage", "sqlite:////proc/autorl-nope/s.db"], "storage: cannot create the folder of '/proc/autorl-nope/s.db'"),
    ("sqlite-not-a-db", lambda w: ["optimize", w.spec(), "--storage", f"sqlite:///{w.copy()}"], "file is not a database"),
    ("pg-unreachable-before-collecting", lambda w: ["optimize", w.spec(dataset=_collectable(w)), "--storage", PG_NOBODY], "storage: cannot open"),
    ("artifacts-before-collecting", lambda w: ["optimize", w.spec(dataset=_collectable(w), storage={**w.good["storage"], "artifacts": str(w.file())})], "artifacts: cannot write to"),
    ("worker-pg-unreachable", lambda w: ["worker", w.spec(), "--storage", PG_NOBODY], f"storage: cannot open {PG_NOBODY}: connection failed"),
    ("worker-no-study", lambda w: ["worker", w.spec(), "--storage", f"sqlite:///{w.root / 'none.db'}"], "no study 'tiny' in sqlite:///"),
    # -- the artifact root -------------------------------------------------------------------
    ("artifacts-a-file", lambda w: ["optimize", w.storage(artifacts=str(w.file()))], "artifacts: cannot write to"),
    ("artifacts-under-a-file", lambda w: ["optimize", w.storage(artifacts=str(w.file() / "sub"))], "afile is not a directory"),
    ("artifacts-unwritable", lambda w: ["optimize", w.storage(artifacts="/proc/autorl-artifacts")], "artifacts: cannot write to /proc/autorl-artifacts"),
    ("worker-artifacts-a-file", lambda w: ["worker", w.spec(), "--storage", "sqlite:///w.db", "--artifacts", str(w.file())], "artifacts: cannot write to"),
    # -- the dataset -------------------------------------------------------------------------
    ("no-dataset", lambda w: ["optimize", w.spec(dataset={"path": str(w.root / "none.h5")})], "none.h5: no such dataset, and no collect settings"),
    ("dataset-0d", lambda w: ["optimize", w.with_dataset(_replace("rewards", np.float32(1.0)))], "bad.h5: rewards: must be an array with one entry per transition, got a 0-d (scalar) value"),
    ("dataset-strings", lambda w: ["optimize", w.with_dataset(_replace("terminals", np.array([b"yes", b"no"])))], "bad.h5: terminals: must hold numbers, got dtype |S3"),
    ("dataset-group", lambda w: ["optimize", w.with_dataset(_group("observations"))], "bad.h5: observations: must be an array, found an HDF5 group"),
    ("dataset-layout-shape", lambda w: ["optimize", w.with_dataset(_layout({"observation": [0, 10, 3], "achieved_goal": [10, 13], "desired_goal": [13, 16]}))], "bad.h5: metadata.layout.observation: must be [start, stop] (two integers), got [0, 10, 3]"),
    ("dataset-layout-list", lambda w: ["optimize", w.with_dataset(_layout([[0, 10], [10, 13], [13, 16]]))], "bad.h5: metadata.layout: must be a mapping"),
    ("dataset-behaviour", lambda w: ["optimize", w.with_dataset(_behaviour(9))], "bad.h5: autorl/episode_behaviour: must index metadata.behaviours (0..1), got 9 at episode 2"),
    ("dataset-behaviour-wraps", lambda w: ["optimize", w.with_dataset(_behaviour(65536))], "got 65536 at episode 2"),
    ("dataset-not-hdf5", _not_hdf5, "notes.h5: not a readable HDF5 file"),
    ("dataset-missing-array", lambda w: ["optimize", w.with_dataset(lambda h5: h5.__delitem__("timeouts"))], "bad.h5: missing array(s) timeouts"),
    ("info-0d", lambda w: ["dataset", "info", str(w.dataset(_replace("observations", np.float32(0.0))))], "bad.h5: observations: must be an array"),
    # -- data and tasks from elsewhere, offline selection (issue 15) -------------------------
    ("minari-not-local", lambda w: ["optimize", w.spec(dataset={"path": str(w.root / "data" / "m.h5"), "minari": "nope/none-v0"})], "minari dataset 'nope/none-v0' is not in local Minari storage"),
    ("import-minari-not-local", lambda w: ["dataset", "import", "minari:nope/none-v0", "--out", str(w.root / "m.h5")], "autorl never downloads"),
    ("discrete-task", lambda w: ["optimize", w.spec(task="CartPole-v1")], "task: task CartPole-v1: action space Discrete is not a 1-D Box; PLAS needs continuous actions"),
    ("unregistered-task", lambda w: ["optimize", w.spec(task="Hoper-v5")], "not a registered Gymnasium id"),
    ("dataset-for-another-task", lambda w: ["optimize", w.spec(task="InvertedPendulum-v5")], "holds FetchReachDense data but the spec's task is InvertedPendulum-v5"),
    ("d3rlpy-width-mismatch", lambda w: ["optimize", w.spec(task="Hopper-v5", dataset={"path": str(w.root / "data" / "h.h5"), "d3rlpy": _d3rlpy_file(w)})], "observation width 16 does not match task Hopper-v5 (its env observes 11 values)"),
    ("import-width-mismatch", lambda w: ["dataset", "import", f"d3rlpy:{_d3rlpy_file(w)}", "--task", "Hopper-v5", "--out", str(w.root / "h.h5")], "observation width 16 does not match task Hopper-v5"),
    ("fqe-split-no-heldout", lambda w: ["optimize", _fqe(w, 0.001)], "objective.holdout 0.001 of 40 episodes leaves no held-out episodes; set it to at least 0.025"),
    ("fqe-split-no-training", lambda w: ["optimize", _fqe(w, 0.999)], "leaves no training episodes"),
    ("evaluation-none-env-objective", lambda w: ["optimize", w.spec(evaluation=None)], "evaluation: none leaves nothing to score a trial with; add objective: {{kind: fqe}}"),
    # -- an output that would overwrite an input -------------------------------------------
    ("distill-onto-input", lambda w: _distill(w, "{src}"), "--out {root}/reach.h5: would overwrite the input DATASET {root}/reach.h5"),
    ("distill-onto-input-alias", lambda w: _distill(w, "{root}/sub/../reach.h5"), "would overwrite the input DATASET"),
    ("k-sweep-onto-input", lambda w: ["distill", "k-sweep", str(w.copy()), "--ks", "2,3", "--out", str(w.root / "reach.h5"), "--no-progress"], "k-sweep writes k_sweep.json and k_sweep.html into a directory"),
    ("collect-onto-a-folder", lambda w: ["collect", "--task", "FetchReachDense", "--episodes", "2", "--workers", "1", "--out", str(w.root)], "is a directory; give the HDF5 file to write"),
    ("trim-agents-unfinished", lambda w: ["trim-agents", str(w.root), str(w.root / "out")], "manifest.json: no ddpg-her manifest; give a directory that training wrote"),
    ("trim-agents-into-a-used-folder", lambda w: ["trim-agents", _REACH_AGENTS, str(w.file().parent)], "exists and is not an empty directory; give a new one"),
    ("collect-agents-for-scripted", lambda w: ["optimize", w.spec(dataset={**_collectable(w), "collect": {"episodes": 2, "agents": "x"}})], "agents: only applies to behaviour ddpg-her or sac"),
    ("report-onto-the-db", lambda w: ["report", "tiny", "--out", str(w.file("s.db")), "--storage", f"sqlite:///{w.root / 's.db'}"], "would overwrite the input --storage"),
    ("pretrain-db-is-the-dataset", lambda w: ["pretrain", "--dataset", str(w.copy()), "--storage", f"sqlite:///{w.root / 'reach.h5'}", "--artifacts", str(w.root / "a")], "--storage {root}/reach.h5: would overwrite the input --dataset"),
    ("pretrain-artifacts-is-the-dataset", lambda w: ["pretrain", "--dataset", str(w.copy()), "--storage", f"sqlite:///{w.root / 'r.db'}", "--artifacts", str(w.root / "reach.h5")], "--artifacts {root}/reach.h5: would overwrite the input --dataset"),
    ("train-out-is-the-dataset", lambda w: ["train", "--dataset", str(w.copy()), "--coupled", "--steps", "2", "--out", str(w.root / "reach.h5")], "--out {root}/reach.h5: would overwrite the input --dataset"),
    ("reproduce-onto-its-spec", _reproduce_onto_its_spec, "--out {root}/repro.yaml: is a file; give the results root directory"),
    ("reproduce-window-scale", lambda w: ["reproduce", _REACH_DDPG, "--scale", "cpu", "--window-scale", "half", "--out", str(w.root / "res")], "--window-scale: must be a number in (0, 1] or 'proportional', got 'half'"),
    ("reproduce-window-too-long", lambda w: ["reproduce", _REACH_DDPG, "--scale", "cpu", "--window-scale", "1", "--out", str(w.root / "res")], "window_scale 1.0: adaptive-3-5k uses W = 5000, which needs ≥ (P + 1)·W = 15000 CVAE steps"),
]  # fmt: skip


def _snapshot(root: Path) -> dict[str, tuple[bool, int, int]]:
    return {
        str(p.relative_to(root)): (p.is_dir(), 0 if p.is_dir() else p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
    }


def test_the_table_is_big_enough() -> None:
    assert len(CASES) >= 30
    assert len({name for name, _, _ in CASES}) == len(CASES)


@pytest.mark.parametrize(("build", "expected"), [pytest.param(b, e, id=n) for n, b, e in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    tmp_path: Path, spec_data: Any, reach_h5: Path, build: Callable[[World], list[str]], expected: str
) -> None:
    world = World(root=tmp_path, good=spec_data(), reach=reach_h5)
    args = build(world)
    before = _snapshot(tmp_path)
    res = CliRunner().invoke(app, args)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.exit_code == 2, (args, res.exit_code, res.output, res.exception)
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert expected.format(root=tmp_path) in lines[0], lines[0]
    assert "Traceback" not in res.output
    assert _snapshot(tmp_path) == before, "nothing is written"


@pytest.fixture
def silent_server() -> Any:
    """A local port that accepts TCP connections and never answers (no PostgreSQL behind it)."""
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(16)  # the kernel completes the handshakes; nobody ever reads or writes
    yield f"postgresql://autorl@127.0.0.1:{sock.getsockname()[1]}/autorl"
    sock.close()


@pytest.mark.timeout(60)  # without a connect timeout the check waited forever
@pytest.mark.parametrize("how", ["env", "spec"])
def test_an_unresponsive_database_fails_within_the_connect_timeout(
    tmp_path: Path, spec_data: Any, reach_h5: Path, silent_server: str, how: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import time

    world = World(root=tmp_path, good=spec_data(), reach=reach_h5)
    if how == "env":
        monkeypatch.setenv("AUTORL_DB_CONNECT_TIMEOUT", "2")
        args = ["optimize", world.spec(), "--storage", silent_server]
    else:
        monkeypatch.delenv("AUTORL_DB_CONNECT_TIMEOUT", raising=False)
        args = ["optimize", world.storage(connect_timeout=2), "--storage", silent_server]
    start = time.monotonic()
    res = CliRunner().invoke(app, args)
    elapsed = time.monotonic() - start
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and "timeout expired (no answer within 2 s" in lines[0], lines
    assert elapsed < 2 + 8, f"took {elapsed:.1f} s"  # the timeout, plus start-up on a loaded machine
