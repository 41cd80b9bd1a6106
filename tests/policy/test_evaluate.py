"""Evaluation protocol (Appendix A.3) on FetchReachDense: shapes, statistic, determinism, episode rule."""

from __future__ import annotations

import numpy as np
import pytest

from autorl.data import MIN_SUCCESS_STEPS, make_env, resolve_task, rollout_episode
from autorl.policy import EvaluationConfig, EvaluationResult, PolicyEvaluator, episode_reset_seed, evaluate_policy
from tests.policy.policy_helpers import expert_reach


def _zeros(x: np.ndarray) -> np.ndarray:
    return np.zeros((len(x), 4), np.float32)


def _sync(n_seeds: int = 2, n_episodes: int = 2, n_envs: int | None = 3, seed: int = 0) -> EvaluationConfig:
    return EvaluationConfig(n_seeds=n_seeds, n_episodes=n_episodes, seed=seed, vectorization="sync", n_envs=n_envs)


def test_shapes_statistic_and_dict() -> None:
    r = evaluate_policy(expert_reach, task="FetchReachDense", config=_sync(n_seeds=3, n_episodes=2))
    assert r.episode_rewards.shape == r.episode_lengths.shape == r.episode_success.shape == (3, 2)
    assert r.seeds == (0, 1, 2) and r.n_seeds == 3 and r.n_episodes == 2
    np.testing.assert_allclose(r.per_seed, r.episode_rewards.mean(axis=1))
    assert r.reward_mean == pytest.approx(r.per_seed.mean())
    assert r.reward_std == pytest.approx(np.std(r.per_seed))
    assert r.success_rate == 1.0  # the proportional controller reaches every goal
    assert (r.episode_lengths >= MIN_SUCCESS_STEPS).all() and (r.episode_lengths < 50).all()
    d = r.to_dict()
    for key in ("reward_mean", "reward_std", "success_rate", "per_seed", "n_seeds", "n_episodes", "episode_rewards"):
        assert key in d
    assert len(d["per_seed"]) == 3 and d["n_episodes"] == 2
    back = EvaluationResult.from_dict(d)
    np.testing.assert_array_equal(back.episode_rewards, r.episode_rewards)
    assert back.reward_mean == r.reward_mean
    assert set(r.metrics()) >= {"eval/reward_mean", "eval/reward_std", "eval/success_rate"}


def test_episodes_follow_the_dataset_conversion_rule() -> None:
    """Each evaluation episode equals the data collector's episode from the same reset seed."""

    class Behaviour:
        name = "expert"

        def act(self, obs: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
            from autorl.data import flatten_observation

            return expert_reach(flatten_observation(obs)[None])[0]

    task = resolve_task("FetchReachDense")
    r = evaluate_policy(expert_reach, task=task, config=_sync(n_seeds=2, n_episodes=2, n_envs=2, seed=5))
    env = make_env(task)
    for i, s in enumerate(r.seeds):
        for j in range(r.n_episodes):
            rec = rollout_episode(
                env,
                Behaviour(),
                task=task,
                env_seed=episode_reset_seed(s, j),
                rng=np.random.default_rng(0),
                behaviour=0,
            )
            assert len(rec.rewards) == r.episode_lengths[i, j]
            assert rec.success == r.episode_success[i, j]
            assert float(rec.rewards.astype(np.float64).sum()) == pytest.approx(r.episode_rewards[i, j], abs=1e-5)
    env.close()


def test_time_limit_ends_unsuccessful_episodes() -> None:
    r = evaluate_policy(_zeros, task="FetchReachDense", config=_sync(n_seeds=1, n_episodes=3, n_envs=2))
    assert ((r.episode_lengths == 50) | r.episode_success).all()
    assert (r.episode_lengths[~r.episode_success] == 50).all()


def test_deterministic_and_independent_of_the_vectorisation() -> None:
    cfg = _sync(n_seeds=2, n_episodes=2, n_envs=3)
    with PolicyEvaluator("FetchReachDense", cfg) as ev:
        a = ev.evaluate(expert_reach)
        b = ev.evaluate(expert_reach)  # the vector env is reused across calls
    np.testing.assert_array_equal(a.episode_rewards, b.episode_rewards)
    np.testing.assert_array_equal(a.episode_lengths, b.episode_lengths)
    c = evaluate_policy(expert_reach, task="FetchReachDense", config=_sync(n_seeds=2, n_episodes=2, n_envs=1))
    np.testing.assert_array_equal(a.episode_rewards, c.episode_rewards)
    d = evaluate_policy(expert_reach, task="FetchReachDense", config=_sync(n_seeds=2, n_episodes=2, seed=1))
    assert not np.array_equal(a.episode_rewards, d.episode_rewards)
    np.testing.assert_array_equal(a.episode_rewards[1], d.episode_rewards[0])  # seed 1 is seed 1


def test_async_matches_sync() -> None:
    sync = evaluate_policy(expert_reach, task="FetchReachDense", config=_sync(n_seeds=2, n_episodes=2, n_envs=2))
    cfg = EvaluationConfig(n_seeds=2, n_episodes=2, vectorization="async", n_envs=2, n_workers=2)
    with PolicyEvaluator("FetchReachDense", cfg) as ev:
        assert ev.vectorization == "async"
        asyn = ev.evaluate(expert_reach)
        again = ev.evaluate(expert_reach)
    np.testing.assert_array_equal(sync.episode_rewards, asyn.episode_rewards)
    np.testing.assert_array_equal(asyn.episode_lengths, again.episode_lengths)
    assert asyn.vectorization == "async" and asyn.n_envs == 2 and asyn.n_workers == 2


def test_one_batched_policy_call_per_vector_step() -> None:
    calls: list[int] = []

    def policy(x: np.ndarray) -> np.ndarray:
        calls.append(len(x))
        return _zeros(x)

    r = evaluate_policy(policy, task="FetchReachDense", config=_sync(n_seeds=2, n_episodes=2, n_envs=4))
    assert set(calls) == {4}
    assert len(calls) == r.episode_lengths.max()  # 4 envs, one episode each: steps = longest episode
    calls.clear()
    r = evaluate_policy(policy, task="FetchReachDense", config=_sync(n_seeds=3, n_episodes=2, n_envs=2))
    assert set(calls) == {2}
    # an env that ends an episode starts the next one within the same step: no step is wasted
    assert r.episode_lengths.sum() / 2 <= len(calls) < r.episode_lengths.sum()


def test_bad_action_shape_is_reported() -> None:
    with pytest.raises(ValueError, match="actions of shape"):
        evaluate_policy(lambda x: np.zeros((len(x), 3)), task="FetchReachDense", config=_sync(n_seeds=1, n_episodes=1))
