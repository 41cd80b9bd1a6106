"""The ddpg-her behaviour family (Section 4.2): config, medium-expert choice, training, behaviours."""

from __future__ import annotations

import json
import multiprocessing as mp
import pickle
import shutil
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from autorl.data import _ddpg_her
from autorl.data._ddpg_her import (
    MANIFEST_NAME,
    CheckpointRecord,
    DDPGHERConfig,
    SB3Behaviour,
    ddpg_her_behaviours,
    select_medium_checkpoint,
    train_ddpg_her,
    trim_agents,
)
from autorl.errors import ConfigError, DatasetError, TrainingError

ROOT = Path(__file__).resolve().parents[2]
COMMITTED_REACH = ROOT / "studies" / "agents" / "FetchReachDense-ddpg"
"""The quickstart's agents, committed (trimmed) so a fresh checkout collects without training."""

# ------------------------------------------------------------------------------------------
# Config


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"total_timesteps": 0}, "total_timesteps"),
        ({"n_envs": 0}, "n_envs"),
        ({"eval_episodes": 0}, "eval_episodes"),
        ({"buffer_size": 0}, "buffer_size"),
        ({"learning_starts": -1}, "learning_starts"),
        ({"target_success": 1.0}, "target_success"),
        ({"target_success": -0.1}, "target_success"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"learning_rate": float("nan")}, "learning_rate"),
        ({"noise_sigma": -0.1}, "noise_sigma"),
        ({"noise_theta": 0.0}, "noise_theta"),
        ({"tau": 0.0}, "tau"),
        ({"gamma": 1.5}, "gamma"),
        ({"vec_env": "ray"}, "vec_env"),
        ({"goal_selection_strategy": "random"}, "goal_selection_strategy"),
        ({"medium_basis": "episodes"}, "medium_basis"),
        ({"medium_window": (0.7, 0.6)}, "medium_window"),
        ({"medium_target": 0.5}, "medium_target"),
        ({"checkpoint_every": 300, "resume_every": 1000}, "resume_every"),
        ({"train_reward": "shaped"}, "train_reward"),
        ({"action_noise": "pink"}, "action_noise"),
        ({"net_arch": ()}, "net_arch"),
        ({"net_arch": (64, 0)}, "net_arch"),
        ({"net_arch": (64, True)}, "net_arch"),
        ({"normalize_observations": "yes"}, "normalize_observations"),
        ({"random_eps": 1.5}, "random_eps"),
        ({"action_l2": -1.0}, "action_l2"),
    ],
)
def test_config_rejects_bad_fields_naming_them(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^DDPGHERConfig\.{field}: must "):
        DDPGHERConfig(**kwargs)


def test_config_defaults_are_the_papers_settings() -> None:
    cfg = DDPGHERConfig()
    assert cfg.learning_rate == 3e-4
    assert cfg.n_envs == 4
    assert cfg.goal_selection_strategy == "future"
    assert cfg.n_sampled_goal == 4
    assert cfg.target_success == 0.9
    assert cfg.medium_window == (0.6, 0.7)
    # SB3 defaults kept
    assert (cfg.buffer_size, cfg.batch_size, cfg.tau, cfg.gamma) == (1_000_000, 256, 0.005, 0.99)


@pytest.mark.parametrize("task", ["FetchReachDense", "FetchPushDense", "FetchPickAndPlaceDense", "FetchSlideDense"])
def test_resolve_fills_every_cadence_consistently(task: str) -> None:
    cfg = DDPGHERConfig().resolve(task)
    assert cfg.total_timesteps and cfg.eval_every and cfg.checkpoint_every and cfg.resume_every
    assert cfg.resume_every % cfg.checkpoint_every == 0
    # explicit values win; resume_every follows a custom checkpoint cadence
    custom = DDPGHERConfig(total_timesteps=5_000, eval_every=700, checkpoint_every=300).resolve(task)
    assert (custom.total_timesteps, custom.eval_every, custom.checkpoint_every) == (5_000, 700, 300)
    assert custom.resume_every is not None and custom.resume_every % 300 == 0


def test_resolve_rejects_learning_starts_shorter_than_an_episode_per_env() -> None:
    with pytest.raises(
        ConfigError, match=r"^DDPGHERConfig.learning_starts: must be ≥ n_envs × max_episode_steps = 200"
    ):
        DDPGHERConfig(learning_starts=100).resolve("FetchReachDense")
    with pytest.raises(DatasetError, match="unknown task"):
        DDPGHERConfig().resolve("CartPole-v1")


def test_config_round_trips_through_dict_and_rejects_unknown_keys() -> None:
    cfg = DDPGHERConfig(seed=3, noise_sigma=0.1, medium_basis="timesteps").resolve("FetchPushDense")
    data = json.loads(json.dumps(cfg.to_dict()))
    assert DDPGHERConfig.from_dict(data) == cfg
    other = DDPGHERConfig(
        train_reward="sparse", action_noise="normal", net_arch=[256, 256], normalize_observations=True
    )  # type: ignore[arg-type]
    assert other.net_arch == (256, 256) and hash(other)  # a list becomes a tuple: the config stays hashable
    assert DDPGHERConfig.from_dict(json.loads(json.dumps(other.to_dict()))) == other
    old = {
        k: v for k, v in data.items() if k not in ("train_reward", "action_noise", "net_arch", "normalize_observations")
    }
    assert DDPGHERConfig.from_dict(old) == cfg  # a manifest from before these fields: the paper's settings
    with pytest.raises(ConfigError, match=r"^DDPGHERConfig.lr: unknown field"):
        DDPGHERConfig.from_dict({**data, "lr": 1e-3})
    with pytest.raises(ConfigError, match=r"^DDPGHERConfig.schema: must be 1 .*, got 99"):
        DDPGHERConfig.from_dict({**data, "schema": 99})


# ------------------------------------------------------------------------------------------
# Medium-expert choice (pure)


def _manifest(rows: list[tuple[int, float, float | None]], expert: tuple[int, float]) -> dict[str, Any]:
    """A hand-made manifest: (timesteps, wall seconds, eval success) per checkpoint."""
    ckpts = [
        {"file": f"checkpoints/ckpt_{t:010d}.zip", "timesteps": t, "wall_seconds": w, "eval_success": s}
        for t, w, s in rows
    ]
    t, w = expert
    e = {"file": f"checkpoints/ckpt_{t:010d}.zip", "timesteps": t, "wall_seconds": w, "eval_success": 0.95}
    return {"checkpoints": [*ckpts, {**e, "kind": "expert"}], "expert": e}


def _choose(manifest: dict[str, Any], **kwargs: Any) -> Any:
    ckpts = [CheckpointRecord.from_dict(c) for c in manifest["checkpoints"]]
    return select_medium_checkpoint(ckpts, CheckpointRecord.from_dict(manifest["expert"]), **kwargs)


def test_medium_is_the_in_window_checkpoint_nearest_65_percent() -> None:
    m = _manifest([(1000, 10.0, 0.1), (2000, 61.0, None), (3000, 66.0, 0.3), (4000, 69.0, 0.5)], (5000, 100.0))
    choice = _choose(m)
    assert choice.checkpoint.timesteps == 3000
    assert choice.in_window
    assert choice.fraction == pytest.approx(0.66)


def test_medium_falls_back_to_the_nearest_and_says_so() -> None:
    m = _manifest([(1000, 20.0, 0.0), (2000, 55.0, 0.1), (3000, 80.0, 0.4)], (4000, 100.0))
    choice = _choose(m)
    assert choice.checkpoint.timesteps == 2000  # |0.55-0.65| < |0.80-0.65|
    assert not choice.in_window


def test_medium_window_is_inclusive_and_ties_go_to_the_earlier() -> None:
    m = _manifest([(1000, 60.0, 0.1), (2000, 70.0, 0.2)], (3000, 100.0))
    choice = _choose(m)
    assert choice.checkpoint.timesteps == 1000
    assert choice.in_window


def test_medium_only_considers_checkpoints_before_the_expert() -> None:
    # a checkpoint after the expert (possible when the cap path takes an earlier one) is ignored
    m = _manifest([(1000, 30.0, 0.0), (9000, 65.0, 1.0)], (5000, 100.0))
    assert _choose(m).checkpoint.timesteps == 1000


def test_medium_basis_timesteps_ignores_wall_time() -> None:
    # wall time says 2000 (0.65), timesteps say 3000 (0.6)
    m = _manifest([(2000, 65.0, 0.1), (3000, 90.0, 0.2)], (5000, 100.0))
    assert _choose(m).checkpoint.timesteps == 2000
    assert _choose(m, basis="timesteps").checkpoint.timesteps == 3000


def test_medium_needs_an_earlier_checkpoint_and_a_positive_time() -> None:
    with pytest.raises(TrainingError, match="no checkpoint precedes the expert"):
        _choose(_manifest([], (5000, 100.0)))
    with pytest.raises(TrainingError, match="non-positive wall_seconds"):
        _choose(_manifest([(1000, 0.0, 0.0)], (5000, 0.0)))


# ------------------------------------------------------------------------------------------
# Files, errors, behaviours (no training)


def _write(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(data if isinstance(data, str) else json.dumps(data))


def test_corrupt_or_foreign_manifest_is_a_training_error_naming_the_file(tmp_path: Path) -> None:
    _write(tmp_path / "a" / MANIFEST_NAME, "{not json")
    with pytest.raises(TrainingError, match=r"a/manifest\.json: not a readable ddpg-her manifest"):
        train_ddpg_her("FetchReachDense", out_dir=tmp_path / "a", progress=False)
    _write(tmp_path / "b" / MANIFEST_NAME, {"kind": "something-else"})
    with pytest.raises(TrainingError, match=r"b/manifest\.json: not a ddpg-her manifest"):
        train_ddpg_her("FetchReachDense", out_dir=tmp_path / "b", progress=False)


def _fake_run(out_dir: Path, task: str = "FetchReachDense", **config: Any) -> None:
    cfg = DDPGHERConfig(**config).resolve(task)
    manifest = _ddpg_her._new_manifest(_ddpg_her.resolve_task(task), cfg)
    _write(out_dir / MANIFEST_NAME, manifest)


def test_rerun_refuses_another_task_another_config_or_resume_false(tmp_path: Path) -> None:
    _fake_run(tmp_path, seed=0)
    with pytest.raises(TrainingError, match="trained for task 'FetchReachDense', not 'FetchPushDense'"):
        train_ddpg_her("FetchPushDense", out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="config field seed is 0 there, 1 now"):
        train_ddpg_her("FetchReachDense", DDPGHERConfig(seed=1), out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="a ddpg-her run exists; pass resume=True"):
        train_ddpg_her("FetchReachDense", out_dir=tmp_path, progress=False, resume=False)


def _finished_run(out_dir: Path, expert_file: str = "checkpoints/ckpt_0000001000.zip") -> dict[str, Any]:
    """A manifest of a run that found its expert (files are empty stand-ins: nothing is loaded)."""
    cfg = DDPGHERConfig().resolve("FetchReachDense")
    manifest = _ddpg_her._new_manifest(_ddpg_her.resolve_task("FetchReachDense"), cfg)
    rec = {"timesteps": 1000, "wall_seconds": 10.0, "eval_success": 0.95, "kind": "expert"}
    medium = {**rec, "file": "checkpoints/ckpt_0000000600.zip", "timesteps": 600, "wall_seconds": 6.5}
    manifest.update(
        status="expert",
        checkpoints=[{**rec, "file": expert_file}],
        expert={**rec, "file": expert_file},
        medium={**medium, "fraction": 0.65, "in_window": True},
    )
    for rel in ("checkpoints/ckpt_0000001000.zip", "checkpoints/ckpt_0000000600.zip"):
        _write(out_dir / rel, "stand-in")
    _write(out_dir / MANIFEST_NAME, manifest)
    return manifest


def test_a_finished_run_is_reused_and_its_paths_stay_in_the_run_directory(tmp_path: Path) -> None:
    link = tmp_path / "link"
    (tmp_path / "real").mkdir()
    link.symlink_to(tmp_path / "real")  # the run directory itself may be a symlink
    _finished_run(link)
    res = train_ddpg_her("FetchReachDense", out_dir=link, progress=False)
    assert res.expert_checkpoint == link / "checkpoints/ckpt_0000001000.zip"


@pytest.mark.parametrize(
    ("section", "field", "value"),
    [
        ("expert", "file", "/etc/passwd"),
        ("medium", "file", "../outside/ckpt.zip"),
        ("checkpoints", "file", "checkpoints/../../outside/ckpt.zip"),
        ("resume", "checkpoint", "/tmp/elsewhere.zip"),
        ("resume", "replay_buffer", "../buffer.pkl"),
        ("expert", "file", ""),
        ("resume", "replay_buffer", 3),
    ],
)
def test_manifest_paths_outside_the_run_directory_are_refused(
    tmp_path: Path, section: str, field: str, value: Any
) -> None:
    out = tmp_path / "agents"
    manifest = _finished_run(out)
    if section == "checkpoints":
        manifest["checkpoints"][0][field] = value
    elif section == "resume":
        manifest.update(status="training", resume={"checkpoint": "checkpoints/a.zip", "replay_buffer": "resume/b.pkl"})
        manifest["resume"][field] = value
    else:
        manifest[section][field] = value
    _write(out / MANIFEST_NAME, manifest)
    with pytest.raises(TrainingError) as info:
        train_ddpg_her("FetchReachDense", out_dir=out, progress=False)
    message = str(info.value)
    assert message.startswith(f"{out / MANIFEST_NAME}: ") and "\n" not in message
    assert ("is outside the run directory" in message) or ("must be a path relative to the run directory" in message)


def test_a_manifest_path_through_a_symlink_out_of_the_run_directory_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "agents"
    _finished_run(out)
    (tmp_path / "elsewhere").mkdir()
    _write(tmp_path / "elsewhere" / "evil.zip", "would be cloudpickle")
    (out / "checkpoints" / "evil.zip").symlink_to(tmp_path / "elsewhere" / "evil.zip")
    manifest = _finished_run(out, expert_file="checkpoints/evil.zip")
    assert manifest["expert"]["file"] == "checkpoints/evil.zip"
    with pytest.raises(
        TrainingError, match=r"(checkpoints\[0\]|expert)\.file 'checkpoints/evil\.zip' is outside the run"
    ):
        train_ddpg_her("FetchReachDense", out_dir=out, progress=False)
    # a symlinked subfolder that leads out is refused the same way
    out2 = tmp_path / "agents2"
    out2.mkdir()
    (out2 / "checkpoints").symlink_to(tmp_path / "elsewhere")
    _write(tmp_path / "elsewhere" / "ckpt_0000000600.zip", "x")
    cfg = DDPGHERConfig().resolve("FetchReachDense")
    m = _ddpg_her._new_manifest(_ddpg_her.resolve_task("FetchReachDense"), cfg)
    m.update(status="training", resume={"checkpoint": "checkpoints/evil.zip", "replay_buffer": "resume/b.pkl"})
    _write(out2 / MANIFEST_NAME, m)
    with pytest.raises(TrainingError, match=r"resume\.checkpoint 'checkpoints/evil\.zip' is outside"):
        train_ddpg_her("FetchReachDense", out_dir=out2, progress=False)


def test_behaviour_pickles_without_a_model_and_reports_a_missing_checkpoint(tmp_path: Path) -> None:
    b = SB3Behaviour(name="expert", checkpoint=tmp_path / "nope.zip")
    b2 = pickle.loads(pickle.dumps(b))
    assert (b2.name, b2.checkpoint, b2._model) == ("expert", tmp_path / "nope.zip", None)
    obs = {"observation": np.zeros(10), "achieved_goal": np.zeros(3), "desired_goal": np.zeros(3)}
    with pytest.raises(DatasetError, match=r"nope\.zip: ddpg-her checkpoint not found"):
        b2.act(obs, np.random.default_rng(0))
    _write(tmp_path / "bad.zip", "not a zip")
    with pytest.raises(DatasetError, match=r"bad\.zip: not a loadable SB3 DDPG checkpoint"):
        SB3Behaviour(name="expert", checkpoint=tmp_path / "bad.zip").act(obs, np.random.default_rng(0))


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _push_config() -> DDPGHERConfig:
    import yaml

    from autorl.run import CollectConfig

    spec = yaml.safe_load((ROOT / "studies" / "reproduce-push-ddpg.yaml").read_text())
    collect = CollectConfig(**spec["reproduce"]["scales"]["cpu"]["dataset"]["collect"])
    assert collect.agents == "studies/agents/FetchPushDense-ddpg"
    return collect.ddpg_her_config


@pytest.mark.parametrize("task", ["FetchReachDense", "FetchPushDense"])
def test_committed_agents_are_a_finished_run_that_collection_reuses_as_is(tmp_path: Path, task: str) -> None:
    """The quickstart's Reach agents (the paper's settings) and Push's (its spec's settings)."""
    agents = tmp_path / "agents"
    shutil.copytree(ROOT / "studies" / "agents" / f"{task}-ddpg", agents)
    before = _files(agents)
    config = _push_config() if task == "FetchPushDense" else None
    res = train_ddpg_her(task, config, out_dir=agents, progress=False)
    assert res.reached_target and res.expert_success > 0.9 and res.medium_in_window
    assert 0.6 <= res.medium_fraction <= 0.7
    assert _files(agents) == before  # nothing trained, rewritten or deleted
    assert sum(len(b) for b in before.values()) < 5_000_000  # what the repository carries


def _obs_batch(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "observation": rng.normal(size=(n, 10)).astype(np.float32),
        "achieved_goal": rng.normal(size=(n, 3)).astype(np.float32),
        "desired_goal": rng.normal(size=(n, 3)).astype(np.float32),
    }


def _untrimmed_copy(tmp_path: Path) -> Path:
    """The committed run as training leaves it: optimiser moments, a third checkpoint and a resume point."""
    import torch

    from autorl.data._ddpg_her._sb3 import _load_acting_model

    run = tmp_path / "run"
    shutil.copytree(COMMITTED_REACH, run)
    manifest = json.loads((run / MANIFEST_NAME).read_text())
    del manifest["trimmed"]
    for rec in (manifest["expert"], manifest["medium"]):
        model = _load_acting_model(run / rec["file"])
        for net in (model.actor, model.critic):
            obs = {k: torch.as_tensor(v) for k, v in _obs_batch(4).items()}
            out = net(obs) if net is model.actor else net(obs, model.actor(obs))[0]
            out.sum().backward()
            net.optimizer.step()  # Adam now holds moments, and the weights moved
            net.optimizer.zero_grad()
        model.save(run / rec["file"])
    extra = dict(manifest["checkpoints"][0], file="checkpoints/ckpt_0000000500.zip", timesteps=500)
    shutil.copyfile(run / manifest["medium"]["file"], run / extra["file"])
    (run / "resume").mkdir()
    (run / "resume" / "replay_buffer_0000010000.pkl").write_bytes(b"stand-in")
    manifest["checkpoints"].insert(0, extra)
    manifest["resume"] = {
        "timesteps": 10000,
        "checkpoint": manifest["expert"]["file"],
        "replay_buffer": "resume/replay_buffer_0000010000.pkl",
    }
    (run / MANIFEST_NAME).write_text(json.dumps(manifest))
    return run


def test_trim_agents_keeps_the_two_policies_acting_exactly_as_before_without_optimiser_state(tmp_path: Path) -> None:
    from autorl.data._ddpg_her._sb3 import _load_acting_model

    run = _untrimmed_copy(tmp_path)
    res = trim_agents(run, tmp_path / "trimmed")
    out = tmp_path / "trimmed"
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert [c["timesteps"] for c in manifest["checkpoints"]] == [7000, 10000]
    assert manifest["resume"] is None and manifest["trimmed"]["from"] == str(run)
    assert sorted(_files(out)) == ["checkpoints/ckpt_0000007000.zip", "checkpoints/ckpt_0000010000.zip", MANIFEST_NAME]
    assert (res.expert_timesteps, res.medium_timesteps) == (10000, 7000)
    obs = _obs_batch(64, seed=1)
    for rel in ("checkpoints/ckpt_0000007000.zip", "checkpoints/ckpt_0000010000.zip"):
        before, after = _load_acting_model(run / rel), _load_acting_model(out / rel)
        assert before.actor.optimizer.state and not after.actor.optimizer.state
        assert not after.critic.optimizer.state
        np.testing.assert_array_equal(
            before.predict(obs, deterministic=True)[0], after.predict(obs, deterministic=True)[0]
        )
        assert (out / rel).stat().st_size < 0.6 * (run / rel).stat().st_size
    # the copy is a finished run: collection reuses it without training
    again = train_ddpg_her("FetchReachDense", out_dir=out, progress=False)
    assert again.expert_checkpoint == out / "checkpoints/ckpt_0000010000.zip"


def test_trim_agents_command_prints_the_copy_and_its_size(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from autorl.cli import app

    res = CliRunner().invoke(app, ["trim-agents", str(COMMITTED_REACH), str(tmp_path / "copy"), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["out_dir"] == str(tmp_path / "copy") and out["expert_success"] > 0.9
    assert out["bytes"] == sum(len(b) for b in _files(tmp_path / "copy").values()) < 5_000_000


def test_trim_agents_refuses_an_unfinished_run_and_a_used_destination(tmp_path: Path) -> None:
    _fake_run(tmp_path / "training")
    with pytest.raises(TrainingError, match=r"training/manifest\.json: status 'training'; only a run that found"):
        trim_agents(tmp_path / "training", tmp_path / "out")
    with pytest.raises(TrainingError, match=r"empty/manifest\.json: no ddpg-her manifest"):
        trim_agents(tmp_path / "empty", tmp_path / "out")
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "keep.txt").write_text("mine")
    with pytest.raises(TrainingError, match=r"used: exists and is not an empty directory"):
        trim_agents(COMMITTED_REACH, tmp_path / "used")
    assert (tmp_path / "used" / "keep.txt").read_text() == "mine"
    assert not (tmp_path / "out").exists()
    broken = tmp_path / "broken"  # a listed checkpoint is missing: nothing is left behind
    shutil.copytree(COMMITTED_REACH, broken)
    (broken / "checkpoints" / "ckpt_0000010000.zip").unlink()
    with pytest.raises(TrainingError, match=r"ckpt_0000010000\.zip: checkpoint listed in .* is missing"):
        trim_agents(broken, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken", "training", "used"]


def test_first_ctrl_c_sets_the_flag_and_the_second_aborts() -> None:
    before = signal.getsignal(signal.SIGINT)
    with _ddpg_her._sigint_flag() as flag:
        signal.raise_signal(signal.SIGINT)
        assert flag.is_set()
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) == before


# ------------------------------------------------------------------------------------------
# Reduced real runs on FetchReachDense (slow)

# Small buffer (small resume files), early learning, frequent evals and checkpoints; cadences
# are multiples of n_envs=4 so they fire exactly on them.
_SMALL = {
    "buffer_size": 20_000,
    "learning_starts": 200,
    "eval_every": 400,
    "eval_episodes": 4,
    "checkpoint_every": 200,
    "resume_every": 800,
}


def _act_in_worker(behaviour: SB3Behaviour, obs: dict[str, np.ndarray]) -> np.ndarray:
    return behaviour.act(obs, np.random.default_rng(0))


def _manifest_of(out: Path) -> dict[str, Any]:
    return json.loads((out / MANIFEST_NAME).read_text())


@pytest.mark.slow
def test_reduced_run_caps_resumes_after_ctrl_c_and_yields_acting_behaviours(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from autorl.data._envs import make_env

    out = tmp_path / "agents"
    cfg = DDPGHERConfig(total_timesteps=800, require_target=False, **_SMALL)

    # 1. capped run: flagged result, the last checkpoint stands in for the expert
    with pytest.warns(RuntimeWarning, match="not reached within 800 timesteps"):
        res = train_ddpg_her("FetchReachDense", cfg, out_dir=out, progress=False)
    m = _manifest_of(out)
    assert m["status"] == "cap_reached" and not res.reached_target
    assert [c["timesteps"] for c in m["checkpoints"]] == [200, 400, 600, 800]
    assert [e["timesteps"] for e in m["evaluations"]] == [400, 800]
    assert m["checkpoints"][-1]["kind"] == "final"
    assert res.expert_timesteps == 800 and res.medium_timesteps in (200, 400, 600)
    assert res.medium_success is not None  # evaluated even if it fell between evaluations
    walls = [c["wall_seconds"] for c in m["checkpoints"]]
    assert walls == sorted(walls) and walls[0] > 0
    assert m["resume"]["timesteps"] == 800 and (out / m["resume"]["replay_buffer"]).is_file()
    for c in m["checkpoints"]:
        assert (out / c["file"]).is_file()

    # 2. the same cap again trains nothing; require_target turns it into an error
    assert train_ddpg_her("FetchReachDense", cfg, out_dir=out, progress=False) == res
    strict = DDPGHERConfig(total_timesteps=800, require_target=True, **_SMALL)
    with pytest.raises(TrainingError, match=r"did not exceed target_success=0\.9"):
        train_ddpg_her("FetchReachDense", strict, out_dir=out, progress=False)

    # 3. raise the cap, press Ctrl-C once at 1200 timesteps: state saved, KeyboardInterrupt
    on_step = _ddpg_her._Trainer.on_step

    def on_step_with_ctrl_c(self: Any, model: Any, bar: Any) -> bool:
        if model.num_timesteps >= 1_200 and not self.interrupted.is_set():
            signal.raise_signal(signal.SIGINT)
        return on_step(self, model, bar)

    monkeypatch.setattr(_ddpg_her._Trainer, "on_step", on_step_with_ctrl_c)
    longer = DDPGHERConfig(total_timesteps=1_600, require_target=False, **_SMALL)
    with pytest.raises(KeyboardInterrupt):
        train_ddpg_her("FetchReachDense", longer, out_dir=out, progress=False)
    m = _manifest_of(out)
    assert m["status"] == "interrupted" and m["checkpoints"][-1]["kind"] == "interrupt"
    t_int = m["checkpoints"][-1]["timesteps"]
    assert t_int == 1_200 and m["resume"]["timesteps"] == t_int
    assert len(list((out / "resume").glob("*.pkl"))) == 1  # the old buffer is gone
    monkeypatch.setattr(_ddpg_her._Trainer, "on_step", on_step)

    # 4. rerun: continues from the interrupt, not from zero
    with pytest.warns(RuntimeWarning, match="not reached within 1600 timesteps"):
        res2 = train_ddpg_her("FetchReachDense", longer, out_dir=out, progress=False)
    m = _manifest_of(out)
    assert [s["start_timesteps"] for s in m["sessions"]] == [0, 800, 1_200]
    assert res2.trained_timesteps == res2.expert_timesteps == 1_600
    steps = [c["timesteps"] for c in m["checkpoints"]]
    assert steps == [200, 400, 600, 800, 1_000, 1_200, 1_400, 1_600]
    walls = [c["wall_seconds"] for c in m["checkpoints"]]
    assert walls == sorted(walls)

    # 5. behaviours: reuse without training, picklable, valid actions, also in a worker process
    expert, medium = ddpg_her_behaviours("FetchReachDense", longer, out_dir=out, progress=False)
    assert (expert.name, medium.name) == ("expert", "medium-expert")
    assert expert.checkpoint == res2.expert_checkpoint and medium.checkpoint == res2.medium_checkpoint
    env = make_env("FetchReachDense")
    obs, _ = env.reset(seed=0)
    clone = pickle.loads(pickle.dumps(expert))
    a = clone.act(obs, np.random.default_rng(0))
    assert a.dtype == np.float32 and a.shape == (4,) and np.all(np.abs(a) <= 1.0)
    np.testing.assert_array_equal(a, expert.act(obs, np.random.default_rng(1)))  # deterministic
    with mp.get_context("forkserver").Pool(1) as pool:
        b = pool.apply(_act_in_worker, (medium, obs))
    assert b.dtype == np.float32 and b.shape == (4,) and np.all(np.abs(b) <= 1.0)


@pytest.mark.slow
def test_reduced_run_stops_at_the_expert_and_picks_the_medium(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # real training, scripted evaluation outcomes: the 4th evaluation (1600 timesteps) "succeeds";
    # the 5th is the medium-expert's own evaluation
    outcomes = iter([0.0, 0.25, 0.5, 1.0, 0.375])
    calls: list[int] = []

    def scripted_success(model: Any, task: Any, **kwargs: Any) -> float:
        calls.append(int(model.num_timesteps))
        return next(outcomes)

    # patched where the training run looks it up (the package re-exports it, but calls go via _trainer)
    monkeypatch.setattr(_ddpg_her._trainer, "evaluate_success", scripted_success)
    out = tmp_path / "agents"
    cfg = DDPGHERConfig(total_timesteps=5_000, medium_basis="timesteps", **_SMALL)
    res = train_ddpg_her("FetchReachDense", cfg, out_dir=out, progress=False)
    assert calls == [400, 800, 1_200, 1_600, 1_000]
    assert res.reached_target and res.expert_success == 1.0 and res.expert_timesteps == 1_600
    # candidates 200..1400 → fractions 0.125..0.875; 1000 (0.625) is the one in [0.6, 0.7]
    # and has no evaluation of its own → evaluated once, afterwards
    assert res.medium_timesteps == 1_000 and res.medium_in_window
    assert res.medium_fraction == pytest.approx(0.625)
    assert res.medium_success == 0.375
    m = _manifest_of(out)
    assert m["status"] == "expert" and m["resume"] is None
    assert not list((out / "resume").glob("*.pkl"))  # buffer dropped once the expert exists
    assert m["expert"]["kind"] == "expert" and m["medium"]["timesteps"] == 1_000
    # a rerun (even with a larger cap) returns the same agents without training
    again = train_ddpg_her(
        "FetchReachDense",
        DDPGHERConfig(total_timesteps=9_000, medium_basis="timesteps", **_SMALL),
        out_dir=out,
        progress=False,
    )
    assert again == res and len(_manifest_of(out)["sessions"]) == 1


@pytest.mark.slow
def test_sparse_normalised_run_saves_statistics_resumes_them_and_acts_through_them(tmp_path: Path) -> None:
    """The non-paper recipe (sparse training reward, observation normalisation, Gaussian noise,
    own layers): rewards in the buffer are the sparse ones, each checkpoint carries its
    statistics, a resumed run continues them, and behaviours and evaluation normalise."""
    from stable_baselines3 import DDPG

    from autorl.data._ddpg_her._sb3 import NormalizedPolicy, _load_normalizer, normalization_path
    from autorl.data._envs import make_env

    out = tmp_path / "agents"
    recipe = {
        "train_reward": "sparse",
        "normalize_observations": True,
        "action_noise": "normal",
        "net_arch": (32, 32),
        "random_eps": 0.3,
        "action_l2": 1.0,
    }
    cfg = DDPGHERConfig(total_timesteps=800, require_target=False, **recipe, **_SMALL)  # type: ignore[arg-type]
    models: list[Any] = []
    on_step = _ddpg_her._Trainer.on_step

    def spy(self: Any, model: Any, bar: Any) -> bool:
        if not models or models[-1] is not model:
            models.append(model)
        return on_step(self, model, bar)

    with pytest.MonkeyPatch.context() as mp_:
        mp_.setattr(_ddpg_her._Trainer, "on_step", spy)
        with pytest.warns(RuntimeWarning, match="not reached"):
            train_ddpg_her("FetchReachDense", cfg, out_dir=out, progress=False)
        model = models[-1]
        buffer = model.replay_buffer
        rewards = buffer.rewards[: buffer.pos].ravel()
        assert set(np.unique(rewards)) <= {-1.0, 0.0}, "the agents learn from the sparse reward"
        assert model.actor.mu[0].out_features == 32  # net_arch reached the policy
        m = _manifest_of(out)
        for c in m["checkpoints"]:
            assert normalization_path(out / c["file"]).is_file(), c["file"]
        first = _load_normalizer(normalization_path(out / m["checkpoints"][-1]["file"]))
        # 4 envs' first observations + 800 steps (VecNormalize's count starts at 1e-4)
        assert first.obs_rms["observation"].count == pytest.approx(4 + 800 + 1e-4, rel=1e-9)

        longer = DDPGHERConfig(total_timesteps=1_200, require_target=False, **recipe, **_SMALL)  # type: ignore[arg-type]
        with pytest.warns(RuntimeWarning, match="not reached"):
            res = train_ddpg_her("FetchReachDense", longer, out_dir=out, progress=False)
        assert "q1_forward" in vars(models[-1].critic)  # the resumed model keeps its action penalty
        assert models[-1].random_eps == 0.3
        resumed = models[-1].get_vec_normalize_env()
        # continued from the saved statistics (+ the restarted envs' first observations + 400 steps)
        assert resumed.obs_rms["observation"].count == pytest.approx(804 + 4 + 400 + 1e-4, rel=1e-9)

    expert, _medium = ddpg_her_behaviours("FetchReachDense", longer, out_dir=out, progress=False)
    env = make_env("FetchReachDense")
    obs, _ = env.reset(seed=0)
    a = expert.act(obs, np.random.default_rng(0))
    loaded = expert._get_model()
    assert isinstance(loaded, NormalizedPolicy)
    raw = loaded.model
    assert isinstance(raw, DDPG) and raw.num_timesteps == res.expert_timesteps
    stats = _load_normalizer(normalization_path(res.expert_checkpoint))
    want, _ = raw.predict(stats.normalize_obs(obs), deterministic=True)
    np.testing.assert_allclose(a, want, rtol=1e-6)
    unnormalised, _ = raw.predict(obs, deterministic=True)
    assert not np.allclose(a, unnormalised)  # the statistics matter


def test_random_eps_replaces_the_exploration_action_by_a_uniform_one() -> None:
    from autorl.data._ddpg_her._sb3 import _build_model, _make_vec_env
    from autorl.data._tasks import resolve_fetch_task

    task = resolve_fetch_task("FetchReachDense")
    chosen: dict[float, np.ndarray] = {}
    for eps in (0.0, 1.0):
        cfg = DDPGHERConfig(random_eps=eps, buffer_size=1_000, net_arch=(16,)).resolve(task)
        env = _make_vec_env(task, cfg, seed=0)
        model = _build_model(task, cfg, env)
        assert model.random_eps == eps
        model._last_obs = env.reset()
        model.num_timesteps = cfg.learning_starts  # past the warm-up
        policy, _ = model.predict(model._last_obs, deterministic=True)
        actions = [model._sample_action(cfg.learning_starts, None, cfg.n_envs) for _ in range(50)]
        env.close()
        for action, buffer_action in actions:
            assert action.shape == (4, 4) and np.all(np.abs(action) <= 1.0)
            np.testing.assert_allclose(action, buffer_action, atol=1e-6)  # [-1, 1] actions: stored as taken
        chosen[eps] = np.stack([a for a, _ in actions])
        if eps == 0.0:  # no noise: the policy's own action
            np.testing.assert_allclose(chosen[eps], np.broadcast_to(policy, chosen[eps].shape), atol=1e-6)
    uniform = chosen[1.0].ravel()
    assert uniform.std() == pytest.approx(1 / np.sqrt(3), rel=0.1)  # U(-1, 1), not the policy's
    assert np.abs(uniform.mean()) < 0.1


def test_action_l2_penalises_the_actors_objective_only() -> None:
    import torch

    from autorl.data._ddpg_her._sb3 import _build_model, _make_vec_env
    from autorl.data._tasks import resolve_fetch_task

    task = resolve_fetch_task("FetchReachDense")
    cfg = DDPGHERConfig(action_l2=2.0, buffer_size=1_000, net_arch=(16,)).resolve(task)
    env = _make_vec_env(task, cfg, seed=0)
    model = _build_model(task, cfg, env)
    obs, _ = model.policy.obs_to_tensor(env.reset())
    env.close()
    actions = torch.rand(4, 4) * 2 - 1
    with torch.no_grad():
        q_both = model.critic(obs, actions)  # what the critic's TD loss uses: unchanged
        penalised = model.critic.q1_forward(obs, actions)
    np.testing.assert_allclose(
        penalised.numpy(), (q_both[0] - 2.0 * (actions**2).mean(dim=1, keepdim=True)).numpy(), rtol=1e-5, atol=1e-6
    )
    plain = _build_model(
        task, DDPGHERConfig(buffer_size=1_000, net_arch=(16,)).resolve(task), _make_vec_env(task, cfg, 0)
    )
    assert "q1_forward" not in vars(plain.critic)  # λ = 0: SB3's own method
