"""``autorl dashboard`` serves the study (and our user attrs) over HTTP on a loopback port."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import optuna


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_dashboard_reads_the_study_back(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'd.db'}"
    study = optuna.create_study(study_name="dash", storage=url, direction="maximize")
    trial = study.ask()
    trial.set_user_attr("cvae_key", "ab" * 32)
    study.tell(trial, -3.5)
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
            str(tmp_path / "art"),
            "--port",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ},
    )
    try:
        deadline = time.monotonic() + 60
        body = None
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies", timeout=2) as r:
                    body = json.loads(r.read())
                break
            except OSError:
                time.sleep(0.3)
        assert body is not None, "dashboard never answered"
        studies = body["study_summaries"]
        assert [s["study_name"] for s in studies] == ["dash"]
        sid = studies[0]["study_id"]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies/{sid}?after=0", timeout=5) as r:
            detail = json.loads(r.read())
        assert detail["name"] == "dash"
        attrs = detail["trials"][0]["user_attrs"]
        assert {"key": "cvae_key", "value": "ab" * 32} in attrs
    finally:
        proc.terminate()
        proc.wait(timeout=10)
