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


def test_ddpg_her_settings_reach_training(tmp_path: Path, monkeypatch) -> None:
    """``--ddpg-her KEY=VALUE`` builds the config the agents train with (training itself is faked)."""
    import autorl.data._ddpg_her as ddpg
    from autorl.data._scripted import scripted_behaviours

    seen = {}

    def fake(task, config, *, out_dir, progress):
        seen.update(task=task, config=config, out_dir=out_dir)
        return scripted_behaviours(task)

    monkeypatch.setattr(ddpg, "ddpg_her_behaviours", fake)
    out, agents = tmp_path / "push.h5", tmp_path / "fresh-agents"
    args = ["collect", "--task", "FetchPushDense", "--behaviour", "ddpg-her", "--episodes", "2", "--out", str(out)]
    args += ["--workers", "1", "--models-dir", str(agents), "--timesteps", "500000", "--json"]
    for item in ("tau=0.002", "batch_size=512", "net_arch=[256, 256, 256]", "normalize_observations=true"):
        args += ["--ddpg-her", item]
    res = runner.invoke(app, [*args, "--ddpg-her", "train_reward=sparse"])
    assert res.exit_code == 0, res.output
    cfg = seen["config"]
    assert (cfg.tau, cfg.batch_size, cfg.net_arch, cfg.normalize_observations) == (0.002, 512, (256, 256, 256), True)
    assert (cfg.train_reward, cfg.total_timesteps, cfg.gamma) == ("sparse", 500_000, 0.99)  # the rest: defaults
    assert seen["task"] == "FetchPushDense" and Path(seen["out_dir"]) == agents
    assert load_dataset(out).n_episodes == 2


def test_ddpg_her_bad_settings_exit_2_with_one_line(tmp_path: Path) -> None:
    base = ["collect", "--task", "FetchPushDense", "--behaviour", "ddpg-her", "--out", str(tmp_path / "x.h5")]
    base += ["--models-dir", str(tmp_path / "agents")]
    cases = {
        "tau": "must be KEY=VALUE",
        "nope=1": "--ddpg-her nope: unknown field",
        "tau=2": "--ddpg-her tau: must be",
        "net_arch=[0]": "--ddpg-her net_arch:",
        "vec_env=threads": "--ddpg-her vec_env:",
    }
    for item, message in cases.items():
        res = runner.invoke(app, [*base, "--ddpg-her", item])
        assert res.exit_code == 2, (item, res.output)
        lines = [line for line in res.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and message in lines[0], (item, res.stderr)
    scripted = ["collect", "--task", "FetchPushDense", "--out", str(tmp_path / "x.h5"), "--ddpg-her", "tau=0.002"]
    res = runner.invoke(app, scripted)
    assert res.exit_code == 2 and "--behaviour scripted does not use" in res.stderr, res.output
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "agents").exists()
