"""``autorl distill`` / ``autorl distill k-sweep`` in-process with Typer's CliRunner."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from autorl.cli import app
from autorl.data import load_dataset, make_synthetic_dataset, save_dataset

runner = CliRunner()


@pytest.fixture
def dataset_path(tmp_path: Path) -> Path:
    path = tmp_path / "reach.h5"
    save_dataset(make_synthetic_dataset(n_episodes=20, seed=3), path)
    return path


def _args(path: Path, out: Path, *extra: str) -> list[str]:
    return [
        "distill",
        str(path),
        "--alpha",
        "0.5",
        "--k",
        "12",
        "--w-tq",
        "1",
        "--w-saco",
        "1",
        "--tau",
        "0.05",
        "--out",
        str(out),
        "--no-progress",
        *extra,
    ]


def test_distill_json_and_output_file(dataset_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "subset.h5"
    res = runner.invoke(app, _args(dataset_path, out, "--json"))
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert (doc["n_input"], doc["n_unique"], doc["n_selected"]) == (20, 20, 10)
    for key in ("tq", "saco", "success", "score"):
        assert len(doc[key]) == 20, key
    assert len(doc["selected_episode_indices"]) == 10
    assert len(doc["cache_key"]) == 64
    subset = load_dataset(out)
    assert subset.n_episodes == 10
    assert subset.fingerprint() == doc["subset_fingerprint"]
    report = json.loads(Path(doc["report"]).read_text())
    assert report["selected_episode_indices"] == doc["selected_episode_indices"]
    # the default cache lives under $AUTORL_HOME (set to a temp dir by the root conftest)
    cache = Path(os.environ["AUTORL_HOME"]) / "cache" / "distill" / doc["cache_key"]
    assert (cache / "result.json").is_file()


def test_second_run_hits_the_cache_and_the_explicit_run_form_works(dataset_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.h5"
    first = json.loads(runner.invoke(app, _args(dataset_path, out, "--json")).stdout)
    args = _args(dataset_path, tmp_path / "s2.h5", "--json")
    res = runner.invoke(app, [args[0], "run", *args[1:]])
    assert res.exit_code == 0, res.output
    second = json.loads(res.stdout)
    assert second["from_cache"] and not first["from_cache"]
    assert second["selected_episode_indices"] == first["selected_episode_indices"]
    assert load_dataset(tmp_path / "s2.h5").fingerprint() == load_dataset(out).fingerprint()


def test_human_output(dataset_path: Path, tmp_path: Path) -> None:
    res = runner.invoke(app, _args(dataset_path, tmp_path / "s.h5", "--no-cache"))
    assert res.exit_code == 0, res.output
    assert res.stdout.startswith("kept 10 of 20 unique episodes")


def test_k_sweep_writes_json_and_html(dataset_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    res = runner.invoke(
        app,
        [
            *("distill", "k-sweep", str(dataset_path), "--ks", "4,8,16", "--knn", "5", "--grid-size", "10"),
            *("--out", str(out), "--no-progress", "--json"),
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [p["k"] for p in doc["points"]] == [4, 8, 16]
    assert json.loads((out / "k_sweep.json").read_text())["points"] == doc["points"]
    html = (out / "k_sweep.html").read_text()
    assert "<html>" in html and "Figure 5" in html


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--alpha", "0"], "DistillConfig.alpha: must be in (0, 1], got 0.0"),
        (["--alpha", "1.5"], "DistillConfig.alpha: must be in (0, 1], got 1.5"),
        (["--k", "100000"], "DistillConfig.k: must be ≤ "),
        (["--k", "0"], "DistillConfig.k: must be an integer ≥ 1, got 0"),
        (["--tau", "0"], "DistillConfig.tau: must be a number > 0, got 0.0"),
        (["--w-tq", "-1"], "DistillConfig.w_tq: must be a number ≥ 0, got -1.0"),
        (["--w-saco", "-1"], "DistillConfig.w_saco: must be a number ≥ 0, got -1.0"),
        (["--min-length", "0"], "DistillConfig.min_length: must be an integer ≥ 1, got 0"),
        (["--min-length", "999"], "DistillConfig.min_length: must be ≤ "),
        (["--gamma", "0"], "DistillConfig.gamma: must be in (0, 1], got 0.0"),
        (["--alpha", "0.01"], "DistillConfig.alpha: must be ≥ "),
    ],
)
def test_bad_parameters_exit_2_with_one_line(dataset_path: Path, tmp_path: Path, extra: list[str], needle: str) -> None:
    out = tmp_path / "x.h5"
    res = runner.invoke(app, _args(dataset_path, out, *extra))
    assert res.exit_code == 2, res.output
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {needle}"), res.stderr
    assert not out.exists()


def test_dataset_errors_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"nope")
    for path in (tmp_path / "missing.h5", bad):
        res = runner.invoke(app, ["distill", str(path), "--out", str(tmp_path / "x.h5")])
        assert res.exit_code == 2, res.output
        assert res.stderr.startswith("error: ") and len(res.stderr.strip().splitlines()) == 1


def test_k_sweep_bad_ks_exit_2(dataset_path: Path, tmp_path: Path) -> None:
    for ks, needle in [
        ("5,x", "--ks: must be comma-separated integers"),
        ("", "KSweepConfig.ks: "),
        ("4,4", "distinct"),
    ]:
        res = runner.invoke(app, ["distill", "k-sweep", str(dataset_path), "--ks", ks, "--out", str(tmp_path)])
        assert res.exit_code == 2, res.output
        assert needle in res.stderr


def test_help_lists_both_forms() -> None:
    res = runner.invoke(app, ["distill", "--help"])
    assert res.exit_code == 0
    assert "k-sweep" in res.stdout and "run" in res.stdout
