"""The shipped specs end to end on a fresh directory.

``studies/smoke.yaml`` (about a minute, does not learn) carries the plumbing checks: resume, the
dashboard, kept policies, export. ``studies/quickstart.yaml`` carries the promise: its best trial
reaches ≥ 0.8 success on the held-out test seeds (issue 14; an assertion of quality, not of time).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState
from typer.testing import CliRunner

from autorl.cli import app

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def test_smoke_study_end_to_end(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "studies").mkdir()
    shutil.copy(ROOT / "studies" / "smoke.yaml", tmp_path / "studies" / "smoke.yaml")
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["optimize", "studies/smoke.yaml", "--json"])
    assert res.exit_code == 0, res.output[-3000:]
    summary = json.loads(res.stdout[res.stdout.index("{") :])
    assert summary["n_complete"] + summary["n_pruned"] >= 8
    assert summary["n_failed"] == 0
    compute = summary["compute"]
    assert compute["distinct_cvae_keys"] >= 2
    assert compute["cvae_trainings"] == compute["distinct_cvae_keys"]
    assert compute["cvae_reuses"] == compute["n_trials"] - compute["cvae_trainings"]
    assert compute["cvae_seconds_saved"] > 0
    db = tmp_path / "studies" / "smoke.db"
    assert db.exists()
    study = optuna.load_study(study_name="smoke", storage=f"sqlite:///{db}")
    assert not study.get_trials(states=(TrialState.RUNNING,))
    # optuna-dashboard's own app reads the file
    import optuna_dashboard

    assert optuna_dashboard.wsgi(f"sqlite:///{db}") is not None
    # rerunning resumes: nothing new runs
    res = CliRunner().invoke(app, ["optimize", "studies/smoke.yaml", "--json"])
    assert res.exit_code == 0
    assert len(optuna.load_study(study_name="smoke", storage=f"sqlite:///{db}").trials) == len(study.trials)


def test_quickstart_learns_on_the_held_out_seeds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The main job a newcomer runs finds a policy that solves FetchReachDense on seeds it never tuned on.

    As in a fresh checkout: the spec and its committed agents, nothing else; the agents are used as
    they are (collection trains nothing)."""
    (tmp_path / "studies").mkdir()
    shutil.copy(ROOT / "studies" / "quickstart.yaml", tmp_path / "studies" / "quickstart.yaml")
    agents = tmp_path / "studies" / "agents" / "FetchReachDense-ddpg"
    shutil.copytree(ROOT / "studies" / "agents" / "FetchReachDense-ddpg", agents)
    committed = {p: p.read_bytes() for p in agents.rglob("*") if p.is_file()}
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["optimize", "studies/quickstart.yaml", "--json"])
    assert res.exit_code == 0, res.output[-3000:]
    summary = json.loads(res.stdout[res.stdout.index("{") :])
    assert summary["n_failed"] == 0
    assert {p: p.read_bytes() for p in agents.rglob("*") if p.is_file()} == committed
    assert not (tmp_path / "studies" / "data" / "quickstart-reach-ddpg-agents").exists()
    assert summary["compute"]["cvae_trainings"] == summary["compute"]["distinct_cvae_keys"] == 2
    study = optuna.load_study(study_name="quickstart", storage=f"sqlite:///{tmp_path / 'studies' / 'quickstart.db'}")
    tested = [t for t in study.get_trials(states=(TrialState.COMPLETE,)) if "test_success_rate" in t.user_attrs]
    assert len(tested) == 3
    assert tested[0].user_attrs["test_seeds"] == list(range(100, 110))
    best = max(tested, key=lambda t: t.value)
    assert best.user_attrs["test_success_rate"] >= 0.8, best.user_attrs


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_smoke_study_leaves_policies_the_dashboard_serves_and_export_reproduces_the_test_score(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """DESIGN.md §8: top-k policies are trial artifacts (downloaded back through optuna-dashboard's
    HTTP API), and ``autorl export --best`` + ``autorl evaluate`` on the test seeds give the stored score."""
    import os
    import subprocess
    import sys
    import time
    import urllib.request

    import d3rlpy

    (tmp_path / "studies").mkdir()
    shutil.copy(ROOT / "studies" / "smoke.yaml", tmp_path / "studies" / "smoke.yaml")
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["optimize", "studies/smoke.yaml", "--json"])
    assert res.exit_code == 0, res.output[-3000:]
    url = f"sqlite:///{tmp_path / 'studies' / 'smoke.db'}"
    study = optuna.load_study(study_name="smoke", storage=url)
    kept = {
        t.number: t.user_attrs["policy_artifact_id"]
        for t in study.get_trials(states=(TrialState.COMPLETE,))
        if "policy_artifact_id" in t.user_attrs and "policy_artifact_removed" not in t.user_attrs
    }
    assert 1 <= len(kept) <= 5
    port = _free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "autorl.cli",
            "dashboard",
            "--storage",
            url,
            "--artifacts",
            "studies/artifacts",
            "--port",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ},
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"{base}/api/studies", timeout=2) as r:
                    sid = next(
                        s["study_id"] for s in json.loads(r.read())["study_summaries"] if s["study_name"] == "smoke"
                    )
                break
            except OSError:
                assert time.monotonic() < deadline, "dashboard never answered"
                time.sleep(0.3)
        with urllib.request.urlopen(f"{base}/api/studies/{sid}?after=0", timeout=10) as r:
            trials = {t["number"]: t for t in json.loads(r.read())["trials"]}
        for number, artifact_id in kept.items():
            listed = {a["artifact_id"] for a in trials[number]["artifacts"]}
            assert artifact_id in listed  # the trial page lists its policy
            trial_id = trials[number]["trial_id"]
            with urllib.request.urlopen(f"{base}/artifacts/{sid}/{trial_id}/{artifact_id}", timeout=10) as r:
                data = r.read()
            path = tmp_path / f"trial{number}.d3"
            path.write_bytes(data)
            assert d3rlpy.load_learnable(str(path)) is not None  # d3rlpy's own format, downloadable
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    best = max(
        (t for t in study.get_trials(states=(TrialState.COMPLETE,)) if "test_reward_mean" in t.user_attrs),
        key=lambda t: t.value,
    )
    out = tmp_path / "exported"
    res = CliRunner().invoke(
        app, ["export", "smoke", "--best", "--out", str(out), "--storage", url, "--artifacts", "studies/artifacts"]
    )
    assert res.exit_code == 0, res.output[-2000:]
    assert repr(best.user_attrs["test_reward_mean"]) in (out / "model_card.json").read_text()
    seeds = best.user_attrs["test_seeds"]
    assert seeds == list(range(seeds[0], seeds[0] + len(seeds)))
    res = CliRunner().invoke(
        app,
        [
            "evaluate",
            str(out / "policy.d3"),
            "--seeds",
            str(len(seeds)),
            "--eval-seed",
            str(seeds[0]),
            "--episodes",
            "10",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output[-2000:]
    ev = json.loads(res.stdout[res.stdout.index("{") :])
    per_seed = [sum(row) / len(row) for row in ev["episode_rewards"]]
    assert sum(per_seed) / len(per_seed) == pytest.approx(best.user_attrs["test_reward_mean"], abs=1e-9)
