"""``autorl collect`` / ``autorl dataset info`` in-process (Minari's CliRunner habit)."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from autorl.cli import app
from autorl.data import load_dataset

runner = CliRunner()


def test_collect_then_info(tmp_path: Path) -> None:
    out = tmp_path / "reach.h5"
    res = runner.invoke(
        app,
        [
            "collect",
            "--task",
            "FetchReachDense",
            "--behaviour",
            "scripted",
            "--episodes",
            "6",
            "--out",
            str(out),
            "--workers",
            "1",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["episodes"] == 6
    assert summary["behaviour_mix"] == {"expert": 3, "medium-expert": 3}
    assert load_dataset(out).fingerprint() == summary["fingerprint"]
    info = runner.invoke(app, ["dataset", "info", str(out), "--json"])
    assert info.exit_code == 0
    assert json.loads(info.stdout)["fingerprint"] == summary["fingerprint"]


def test_full_gymnasium_id_is_accepted(tmp_path: Path) -> None:
    out = tmp_path / "r.h5"
    res = runner.invoke(
        app,
        ["collect", "--task", "FetchReachDense-v3", "--episodes", "2", "--out", str(out), "--workers", "1", "--json"],
    )
    assert res.exit_code == 0, res.output


def test_bad_inputs_exit_2_with_one_line(tmp_path: Path) -> None:
    cases = [
        ["collect", "--task", "Nope", "--out", str(tmp_path / "x.h5")],
        ["collect", "--task", "FetchReachDense", "--behaviour", "magic", "--out", str(tmp_path / "x.h5")],
        ["collect", "--task", "FetchReachDense", "--episodes", "0", "--out", str(tmp_path / "x.h5")],
        ["dataset", "info", str(tmp_path / "missing.h5")],
    ]
    for args in cases:
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        lines = [line for line in res.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert not (tmp_path / "x.h5").exists()
