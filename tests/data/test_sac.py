"""The ``sac`` behaviour family (issue 15): an SB3 SAC agent trained, resumed and rolled out on a MuJoCo task."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from autorl.data import collect_to_file, load_dataset
from autorl.data._sac import SACConfig, sac_behaviours, train_sac
from autorl.errors import DatasetError

pytestmark = pytest.mark.slow  # SB3 training: ~40 s

TINY = {"checkpoint_every": 300, "learning_starts": 100, "eval_episodes": 1}


def test_training_checkpoints_resumes_and_extends(tmp_path: Path) -> None:
    out = tmp_path / "agents"
    first = train_sac("Hopper-v5", SACConfig(total_timesteps=300, **TINY), out_dir=out, progress=False)
    assert [c["timesteps"] for c in first["checkpoints"]] == [300]
    again = train_sac("Hopper-v5", SACConfig(total_timesteps=300, **TINY), out_dir=out, progress=False)
    assert again["checkpoints"] == first["checkpoints"]  # nothing trained twice
    longer = train_sac("Hopper-v5", SACConfig(total_timesteps=600, **TINY), out_dir=out, progress=False)
    assert [c["timesteps"] for c in longer["checkpoints"]] == [300, 600]
    assert (
        json.loads((out / "manifest.json").read_text())["checkpoints"][-1]["path"] == "checkpoints/sac_0000000600.zip"
    )
    with pytest.raises(DatasetError, match="other settings"):
        train_sac("Hopper-v5", SACConfig(total_timesteps=600, **{**TINY, "learning_starts": 50}), out_dir=out)
    with pytest.raises(DatasetError, match="sac is for non-Fetch tasks"):
        train_sac("FetchReachDense", SACConfig(total_timesteps=300, **TINY), out_dir=tmp_path / "f")


def test_collect_rolls_out_medium_and_expert_with_env_episode_ends(tmp_path: Path) -> None:
    cfg = SACConfig(total_timesteps=600, medium_fraction=0.5, **TINY)
    (expert, medium), provenance = sac_behaviours("Hopper-v5", cfg, out_dir=tmp_path / "agents", progress=False)
    manifest = json.loads((tmp_path / "agents" / "manifest.json").read_text())
    best = max(manifest["checkpoints"], key=lambda c: (c["eval_return"], c["timesteps"]))
    assert expert.checkpoint.endswith(best["path"]) and medium.checkpoint.endswith("sac_0000000300.zip")
    assert provenance["sac"]["expert"]["timesteps"] == best["timesteps"]
    ds = collect_to_file(
        tmp_path / "hopper.h5",
        task="Hopper-v5",
        behaviour="sac",
        n_episodes=4,
        workers=1,
        timesteps=600,
        agents_dir=tmp_path / "agents",
        progress=False,
    )
    back = load_dataset(tmp_path / "hopper.h5")
    assert back.fingerprint() == ds.fingerprint() and ds.metadata.behaviours == ("expert", "medium")
    # an untrained hopper falls: its episodes end terminal (as the env says), before the 1000-step limit
    ends = ds.episode_ends - 1
    assert (ds.terminals[ends] + ds.timeouts[ends] == 1).all() and ds.terminals[ends].any()
    assert (ds.episode_lengths < 1000).all() and not ds.has_success
    assert np.abs(ds.actions).max() <= 1.0
    # the README's recipe, verbatim in form: the CLI reuses the trained agent folder
    from typer.testing import CliRunner

    from autorl.cli import app

    args = ["collect", "--task", "Hopper-v5", "--behaviour", "sac", "--episodes", "4", "--timesteps", "600"]
    args += ["--out", str(tmp_path / "cli.h5"), "--models-dir", str(tmp_path / "agents"), "--workers", "1", "--json"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert load_dataset(tmp_path / "cli.h5").fingerprint() == ds.fingerprint()
