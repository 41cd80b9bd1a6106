"""Datasets from elsewhere (issue 15): local Minari datasets and d3rlpy files → one OfflineDataset.

The Minari datasets are written here with Minari's own ``DataCollector`` (``minari[create]`` is a
test-only dependency), on a MuJoCo env and on a Fetch env, into the test's own local storage.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from autorl.cli import app
from autorl.data import (
    import_d3rlpy,
    import_minari,
    import_to_file,
    load_dataset,
    make_env,
    parse_source,
    scripted_behaviours,
)
from autorl.distill import DistillConfig, distill_dataset
from autorl.errors import DatasetError

minari = pytest.importorskip("minari")


def _collect(env: gym.Env, dataset_id: str, *, episodes: int, act: object = None, seed: int = 0) -> None:
    import warnings

    collector = minari.DataCollector(env)
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        obs, _ = collector.reset(seed=seed + e)
        done = False
        while not done:
            action = act(obs, rng) if callable(act) else collector.action_space.sample()
            obs, _r, terminated, truncated, _ = collector.step(action)
            done = terminated or truncated
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari asks for an author, a permalink, …
        collector.create_dataset(dataset_id=dataset_id, algorithm_name="test-policy")
    collector.close()


@pytest.fixture
def pendulum_id() -> str:
    _collect(gym.make("InvertedPendulum-v5"), "test/pendulum/random-v0", episodes=6)
    return "test/pendulum/random-v0"


@pytest.fixture
def fetch_id() -> str:
    expert = scripted_behaviours("FetchReachDense")[0]
    _collect(make_env("FetchReachDense"), "test/fetch/expert-v0", episodes=4, act=expert.act)
    return "test/fetch/expert-v0"


def test_a_minari_mujoco_dataset_converts_with_actions_in_unit_bounds(pendulum_id: str) -> None:
    raw = minari.load_dataset(pendulum_id)
    episodes = list(raw.iterate_episodes())
    ds = import_minari(pendulum_id)
    assert ds.metadata.task == "InvertedPendulum-v5" and ds.n_episodes == len(episodes)
    assert ds.n_transitions == sum(len(e.actions) for e in episodes)
    np.testing.assert_allclose(ds.actions[: len(episodes[0].actions)], episodes[0].actions / 3.0, rtol=1e-6)
    np.testing.assert_allclose(ds.final_observations[0], episodes[0].observations[-1], rtol=1e-6)
    # InvertedPendulum terminates when it falls: terminal, as the env said
    assert ds.terminals[ds.episode_ends - 1].tolist() == [bool(e.terminations[-1]) for e in episodes]
    assert not ds.has_success and not ds.episode_success.any()
    assert ds.metadata.extra["success_term"] is False
    ds.validate()
    assert import_minari(pendulum_id).fingerprint() == ds.fingerprint()  # over the converted arrays


def test_a_minari_fetch_dataset_keeps_goals_and_the_success_rule(fetch_id: str) -> None:
    raw = list(minari.load_dataset(fetch_id).iterate_episodes())
    ds = import_minari(fetch_id)
    assert ds.metadata.task == "FetchReachDense" and ds.metadata.layout["desired_goal"] == [13, 16]
    # the scripted expert reaches the goal: each episode is cut at its first success (terminal)
    assert ds.episode_success.all() and (ds.episode_lengths < 50).all()
    first = raw[0]
    flat = np.concatenate([first.observations[k] for k in ("observation", "achieved_goal", "desired_goal")], axis=1)
    t = int(ds.episode_lengths[0])
    np.testing.assert_allclose(ds.observations[:t], flat[:t], rtol=1e-6)
    assert np.linalg.norm(flat[t, 10:13] - flat[t, 13:16]) < 0.05  # success seen in the next state
    # the success term of Algorithm 1 reads the goal slices of the converted data
    subset = distill_dataset(ds, DistillConfig(alpha=0.5, k=8), progress=False)
    assert subset.success.all()


def test_a_missing_minari_id_is_refused_without_downloading() -> None:
    with pytest.raises(DatasetError, match=r"not in local Minari storage .*autorl never downloads"):
        import_minari("nowhere/none-v0")


def test_d3rlpy_files_convert_and_keep_their_terminals(tmp_path: Path, pendulum_id: str) -> None:
    ours = import_minari(pendulum_id)
    path = tmp_path / "p-d3rlpy.h5"
    ours.to_d3rlpy().dump(str(path))
    ds = import_d3rlpy(path, task="InvertedPendulum-v5")
    np.testing.assert_array_equal(ds.observations, ours.observations)
    np.testing.assert_array_equal(ds.terminals, ours.terminals)
    assert ds.metadata.extra["final_observation"] == "last"
    with pytest.raises(DatasetError, match="observation width 4 does not match task Hopper-v5"):
        import_d3rlpy(path, task="Hopper-v5")


def test_import_caches_and_refuses_a_file_from_another_source(tmp_path: Path, pendulum_id: str) -> None:
    out = tmp_path / "p.h5"
    ds, converted = import_to_file(parse_source(f"minari:{pendulum_id}"), out)
    assert converted and load_dataset(out).fingerprint() == ds.fingerprint()
    mtime = out.stat().st_mtime_ns
    _, again = import_to_file(parse_source(f"minari:{pendulum_id}"), out)
    assert not again and out.stat().st_mtime_ns == mtime
    with pytest.raises(DatasetError, match="already holds a dataset from"):
        import_to_file(parse_source("minari:other/x-v0"), out)


def test_cli_dataset_import(tmp_path: Path, pendulum_id: str) -> None:
    out = tmp_path / "p.h5"
    res = CliRunner().invoke(app, ["dataset", "import", f"minari:{pendulum_id}", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    assert '"converted": true' in res.stdout and '"task": "InvertedPendulum-v5"' in res.stdout
    assert '"success_rate": null' in res.stdout  # no goals: no success to report
    assert load_dataset(out).metadata.extra["source"] == {"minari": pendulum_id}
