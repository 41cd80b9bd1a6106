"""Off-policy evaluation with d3rlpy FQE on held-out episodes (issue 15)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from autorl.data import HoldoutSplit, OfflineDataset, collect_dataset, scripted_behaviours, split_episodes
from autorl.policy import EvaluationConfig, OfflineEvaluator, OPEConfig, PolicyEvaluator, fqe_score


@pytest.fixture(scope="module")
def heldout() -> OfflineDataset:
    ds = collect_dataset(
        task="FetchReachDense",
        behaviours=scripted_behaviours("FetchReachDense"),
        n_episodes=40,
        behaviour_policy="scripted",
        workers=1,
        progress=False,
    )
    return split_episodes(ds, HoldoutSplit(fraction=0.25))[1]


def _toward_goal(x: np.ndarray) -> np.ndarray:
    move = np.clip((x[:, 13:16] - x[:, 10:13]) * 10.0, -1.0, 1.0)
    return np.concatenate([move, np.zeros((len(x), 1))], axis=1).astype(np.float32)


def _away(x: np.ndarray) -> np.ndarray:
    return -_toward_goal(x)


def test_fqe_ranks_a_goal_seeking_policy_above_one_that_runs_away(heldout: OfflineDataset) -> None:
    cfg = OPEConfig(steps=400)
    good, bad = fqe_score(_toward_goal, heldout, cfg), fqe_score(_away, heldout, cfg)
    assert good.value > bad.value + 0.1, (good, bad)
    assert good.n_episodes == heldout.n_episodes == 10 and good.steps == 400
    assert heldout.episode_success.all() and good.soft_opc is None  # soft-OPC needs successes and failures


def test_soft_opc_contrasts_successful_episodes_with_the_rest(heldout: OfflineDataset) -> None:
    import dataclasses

    ends = heldout.episode_ends[::2] - 1  # every other episode relabelled a failure (timeout)
    terminals, timeouts = heldout.terminals.copy(), heldout.timeouts.copy()
    terminals[ends], timeouts[ends] = 0.0, 1.0
    mixed = dataclasses.replace(heldout, terminals=terminals, timeouts=timeouts)
    assert 0 < mixed.episode_success.sum() < mixed.n_episodes
    r = fqe_score(_toward_goal, mixed, OPEConfig(steps=50))
    assert r.soft_opc is not None and np.isfinite(r.soft_opc)


# d3rlpy samples from numpy's legacy global generator: that is the stream this test guards
def test_fqe_is_seeded_and_leaves_the_callers_random_streams_alone(heldout: OfflineDataset) -> None:
    cfg = OPEConfig(steps=50)
    torch.manual_seed(7)
    np.random.seed(7)  # noqa: NPY002
    expected_t, expected_n = torch.rand(1).item(), np.random.rand()  # noqa: NPY002
    torch.manual_seed(7)
    np.random.seed(7)  # noqa: NPY002
    a = fqe_score(_toward_goal, heldout, cfg)
    assert torch.rand(1).item() == expected_t and np.random.rand() == expected_n  # noqa: NPY002
    b = fqe_score(_toward_goal, heldout, cfg)
    assert a.value == b.value


def test_offline_evaluator_scores_with_and_without_the_env(heldout: OfflineDataset) -> None:
    cfg = OPEConfig(steps=20)
    offline = OfflineEvaluator(heldout, cfg)
    r = offline.evaluate(_toward_goal)
    assert not r.has_episodes and np.isnan(r.reward_mean) and r.ope is not None
    assert set(r.metrics()) == {"ope/fqe_value", "ope/seconds"}
    env = PolicyEvaluator("FetchReachDense", EvaluationConfig(n_seeds=1, n_episodes=2, vectorization="sync"), members=2)
    with OfflineEvaluator(heldout, cfg, env=env) as both:
        members = both.evaluate_members(lambda x, m: np.where((m == 0)[:, None], _toward_goal(x), _away(x)), 2)
    assert all(m.has_episodes and m.ope is not None for m in members)
    assert members[0].reward_mean > members[1].reward_mean  # each member is scored on its own actions
    assert offline.seconds > 0 and both.seconds > 0
    from autorl.policy import EvaluationResult

    back = EvaluationResult.from_dict(r.to_dict())
    assert back.ope == r.ope and not back.has_episodes
