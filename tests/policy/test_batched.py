"""BatchedPLAS: K = 1 equals d3rlpy's decoupled PLAS; member i of K = 4 equals its own K = 1 run.

Tolerance (fp32, CPU, one thread): after 200 steps from the same weights on the same minibatches,
every actor/critic/target parameter agrees with d3rlpy's within 1e-5 (absolute) and every loss
within 1e-5 (relative); measured differences are ~1e-7 (the remaining gap is float rounding of
``baddbmm`` against ``addmm``). Members of a batch are computed by per-member matmuls and
per-member torch Adam, so a member in a batch of 4 matches its solo run to 1e-6.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from autorl.data import make_synthetic_dataset
from autorl.errors import TrainingError
from autorl.latent import CVAEArtifact, CVAEConfig, fit_cvae
from autorl.policy import BatchedPLAS, EvaluationConfig, PolicyConfig, PolicyEvaluator, resolve_precision
from autorl.policy._d3rlpy import TransitionSampler, build_decoupled

SMALL = {"batch_size": 32, "actor_hidden_size": 32, "critic_hidden_size": 32}


@pytest.fixture(scope="module")
def data() -> tuple[Any, CVAEArtifact]:
    torch.set_num_threads(1)
    ds = make_synthetic_dataset(task="FetchReachDense", n_episodes=20, seed=0)
    art = fit_cvae(ds, CVAEConfig(fixed_steps=50, hidden_units=(32,)), progress=False)
    return ds, art


def _state(learner: Any) -> dict[str, dict[str, torch.Tensor]]:
    m = learner.algo.impl.modules
    return {
        n: {k: v.clone() for k, v in getattr(m, n).state_dict().items()}
        for n in ("policy", "q_funcs", "targ_policy", "targ_q_funcs")
    }


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


@pytest.mark.parametrize(
    ("extra", "steps"),
    [
        ({"actor_learning_rate": 3e-4}, 200),
        (
            {
                "n_critics": 3,
                "critic_layer_norm": True,
                "activation": "tanh",
                "critic_hidden_layers": 3,
                "clip_grad_norm": 0.5,
                "optimizer": "adamw",
                "actor_weight_decay": 1e-2,
                "critic_weight_decay": 1e-3,
                "lam": 0.5,
                "gamma": 0.9,
                "tau": 0.05,
            },
            60,
        ),
    ],
)
def test_k1_matches_d3rlpy_decoupled_plas(data: tuple[Any, CVAEArtifact], extra: dict[str, Any], steps: int) -> None:
    ds, art = data
    cfg = PolicyConfig(**SMALL, **extra)
    obs, act = ds.observations.shape[1], ds.actions.shape[1]
    learner = build_decoupled(cfg, art, observation_size=obs, action_size=act, seed=3)
    batched = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=1)
    batched.set_member(0, artifact=art, config=cfg, seed=3, state=_state(learner))
    sampler = TransitionSampler(ds, batch_size=cfg.batch_size, rng=np.random.default_rng(3))
    for _ in range(steps):
        saved = sampler._rng.bit_generator.state
        batch = sampler.sample()
        sampler._rng.bit_generator.state = saved
        idx = sampler._rng.integers(0, len(ds.observations), size=cfg.batch_size)
        ref = learner.update(batch)
        ours = batched.update(idx[None])
        assert ours.critic[0] == pytest.approx(ref["loss/critic"], rel=1e-5)
        assert ours.actor[0] == pytest.approx(ref["loss/actor"], rel=1e-5, abs=1e-6)
    state, mine = _state(learner), batched.member_state(0)
    for name in ("policy", "q_funcs", "targ_policy", "targ_q_funcs"):
        assert _max_diff(state[name], mine[name]) < 1e-5, name


def test_member_of_four_equals_its_solo_run(data: tuple[Any, CVAEArtifact]) -> None:
    ds, art = data
    configs = [
        PolicyConfig(**SMALL, actor_learning_rate=lr, critic_learning_rate=clr, gamma=g, tau=t, lam=lam)
        for lr, clr, g, t, lam in [
            (1e-4, 1e-3, 0.99, 0.005, 0.75),
            (3e-4, 3e-4, 0.95, 0.01, 1.0),
            (1e-3, 2e-3, 0.9, 0.02, 0.5),
            (5e-5, 1e-3, 0.98, 0.005, 0.0),
        ]
    ]
    four = BatchedPLAS(ds, architecture=art.architecture, group=configs[0], slots=4)
    for i, c in enumerate(configs):
        four.set_member(i, artifact=art, config=c, seed=10 + i)
    for _ in range(40):
        four.update()
    for i in (1, 3):
        solo = BatchedPLAS(ds, architecture=art.architecture, group=configs[i], slots=1)
        solo.set_member(0, artifact=art, config=configs[i], seed=10 + i)
        for _ in range(40):
            solo.update()
        a, b = four.member_state(i), solo.member_state(0)
        for name in a:
            assert _max_diff(a[name], b[name]) < 1e-6, (i, name)
        assert four.policy_steps[i] == solo.policy_steps[0] == 40


def test_a_member_starts_from_the_weights_its_seed_builds_in_d3rlpy(data: tuple[Any, CVAEArtifact]) -> None:
    ds, art = data
    cfg = PolicyConfig(**SMALL)
    b = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=2)
    b.set_member(1, artifact=art, config=cfg, seed=7)
    ref = _state(build_decoupled(cfg, art, observation_size=ds.observations.shape[1], action_size=4, seed=7))
    for name, sd in b.member_state(1).items():
        assert _max_diff(ref[name], sd) == 0.0


def test_empty_slots_are_not_stepped_and_refilled_slots_start_fresh(data: tuple[Any, CVAEArtifact]) -> None:
    ds, art = data
    cfg = PolicyConfig(**SMALL)
    b = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=3)
    b.set_member(0, artifact=art, config=cfg, seed=0)
    b.set_member(2, artifact=art, config=cfg, seed=2)
    before = b.member_state(1)
    losses = b.update()
    assert np.isnan(losses.critic[1]) and np.isfinite(losses.critic[[0, 2]]).all()
    assert _max_diff(before["policy"], b.member_state(1)["policy"]) == 0.0
    b.clear_member(0)
    assert b.free_slots() == [0, 1]
    b.set_member(0, artifact=art, config=cfg, seed=5)
    assert b.policy_steps.tolist() == [0, 0, 1]
    fresh = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=1)
    fresh.set_member(0, artifact=art, config=cfg, seed=5)
    b.update()
    fresh.update()
    assert _max_diff(b.member_state(0)["policy"], fresh.member_state(0)["policy"]) < 1e-6


@pytest.mark.parametrize(
    "extra", [{}, {"n_critics": 3, "critic_layer_norm": True, "actor_hidden_layers": 3}], ids=["default", "3-critics"]
)
def test_update_flops_is_what_torch_counts(data: tuple[Any, CVAEArtifact], extra: dict[str, Any]) -> None:
    """The analytic FLOPs of one member's update (benchmarks/batched.py's fraction of peak) equal the
    matmul FLOPs torch's own counter sees in one update of K = 3 members, divided by 3."""
    from torch.utils.flop_counter import FlopCounterMode

    ds, art = data
    cfg = PolicyConfig(**SMALL, **extra)
    b = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=3)
    for slot in range(3):
        b.set_member(slot, artifact=art, config=cfg, seed=slot)
    with FlopCounterMode(display=False) as counter:
        b.update()
    assert counter.get_total_flops() == 3 * b.update_flops()


def test_an_update_computes_only_up_to_the_last_occupied_slot(data: tuple[Any, CVAEArtifact]) -> None:
    """A batch that is not full (a study's first trial alone in K = 8) costs what its members do, and
    a member's numbers do not depend on how many slots the batch has."""
    from torch.utils.flop_counter import FlopCounterMode

    ds, art = data
    cfg = PolicyConfig(**SMALL)
    wide = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=8)
    solo = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=1)
    for b in (wide, solo):
        b.set_member(0, artifact=art, config=cfg, seed=7)
    assert wide.extent == 1
    with FlopCounterMode(display=False) as counter:
        losses = wide.update()
    assert counter.get_total_flops() == wide.update_flops()
    assert np.isnan(losses.critic[1:]).all() and np.isfinite(losses.critic[0])
    for _ in range(9):
        wide.update()
    for _ in range(10):
        solo.update()
    assert _max_diff(wide.member_state(0)["policy"], solo.member_state(0)["policy"]) == 0.0
    states = np.zeros((3, ds.observations.shape[1]), dtype=np.float32)
    assert wide.predict(states).shape == (8, 3, ds.actions.shape[1])
    np.testing.assert_array_equal(wide.predict(states)[0], solo.predict(states)[0])
    wide.set_member(5, artifact=art, config=cfg, seed=8)  # a gap: slots 1-4 computed, not stepped
    assert wide.extent == 6


def test_members_must_share_the_group(data: tuple[Any, CVAEArtifact]) -> None:
    ds, art = data
    b = BatchedPLAS(ds, architecture=art.architecture, group=PolicyConfig(**SMALL), slots=2)
    with pytest.raises(TrainingError, match="n_critics"):
        b.set_member(0, artifact=art, config=PolicyConfig(**SMALL, n_critics=3), seed=0)
    with pytest.raises(TrainingError, match="precision"):
        BatchedPLAS(ds, architecture=art.architecture, group=PolicyConfig(**SMALL), slots=1, precision="fp16")  # type: ignore[arg-type]


def test_auto_precision_takes_bf16_only_where_the_hardware_runs_it(
    data: tuple[Any, CVAEArtifact], monkeypatch: pytest.MonkeyPatch
) -> None:
    from autorl.policy import _precision

    assert resolve_precision("fp32") == "fp32" and resolve_precision("bf16") == "bf16"
    with pytest.raises(TrainingError, match="precision must be auto, fp32 or bf16, got 'fp16'"):
        resolve_precision("fp16")
    for native, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(_precision, "_cpu_has_native_bf16", lambda native=native: native)
        assert resolve_precision("auto", "cpu") == expected
        ds, art = data
        b = BatchedPLAS(ds, architecture=art.architecture, group=PolicyConfig(**SMALL), slots=1, precision="auto")
        assert b.precision == expected
        assert b._actor_views[0].dtype == (torch.bfloat16 if native else torch.float32)
    monkeypatch.undo()
    # this machine's answer agrees with its CPU flags
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    if flags:
        native = "amx_bf16" in flags or "avx512_bf16" in flags
        assert resolve_precision("auto") == ("bf16" if native else "fp32")


def test_export_loads_in_autorl_and_d3rlpy_with_the_same_actions(
    data: tuple[Any, CVAEArtifact], tmp_path: Path
) -> None:
    import d3rlpy

    from autorl.policy import load_policy
    from autorl.policy._checkpoint import write_checkpoint

    ds, art = data
    cfg = PolicyConfig(**SMALL)
    b = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=2)
    b.set_member(0, artifact=art, config=cfg, seed=0)
    b.set_member(1, artifact=art, config=dataclasses.replace(cfg, actor_learning_rate=1e-3), seed=1)
    for _ in range(20):
        b.update()
    learner = b.export_member(1)
    x = ds.observations[:50]
    expected = b.predict(x)[1]
    np.testing.assert_allclose(learner.predict(x), expected, atol=1e-6)
    ckpt = tmp_path / "checkpoint.zip"
    meta = {
        "mode": "decoupled",
        "task": "FetchReachDense",
        "config": b.configs[1].to_dict(),  # type: ignore[union-attr]
        "architecture": learner.architecture.to_dict(),
        "warmup_steps": 0,
        "coupled": None,
        "cvae_key": art.key,
        "dataset_fingerprint": None,
        "seed": 1,
    }
    write_checkpoint(ckpt, learner, meta, policy_steps=20)
    np.testing.assert_allclose(load_policy(ckpt).predict(x), expected, atol=1e-6)
    learner.save_d3(tmp_path / "member.d3")
    stock = d3rlpy.load_learnable(str(tmp_path / "member.d3"))
    np.testing.assert_allclose(np.clip(stock.predict(x), -1, 1), expected, atol=1e-6)


def test_batched_evaluation_equals_each_member_alone(data: tuple[Any, CVAEArtifact]) -> None:
    ds, art = data
    cfg = PolicyConfig(**SMALL)
    b = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=3)
    for i in range(3):
        b.set_member(i, artifact=art, config=cfg, seed=i)
    for _ in range(10):
        b.update()
    ev_cfg = EvaluationConfig(n_seeds=2, n_episodes=2, vectorization="sync")

    def many(states: np.ndarray, members: np.ndarray) -> np.ndarray:
        acts = b.predict(states)
        return acts[np.clip(members, 0, None), np.arange(len(states))]

    with PolicyEvaluator("FetchReachDense", ev_cfg, members=3) as ev:
        together = ev.evaluate_members(many, 3)
    for i in range(3):
        learner = b.export_member(i)
        with PolicyEvaluator("FetchReachDense", ev_cfg) as ev:
            alone = ev.evaluate(learner.predict)
        # float32: a stacked (batched) matmul and a single one may round differently on some CPUs
        # (seen: 1.5e-8 relative on episode rewards); a member mix-up differs by far more
        np.testing.assert_allclose(together[i].episode_rewards, alone.episode_rewards, rtol=1e-6)
        assert (together[i].episode_success == alone.episode_success).all()


def test_bf16_runs_and_keeps_fp32_master_weights(data: tuple[Any, CVAEArtifact]) -> None:
    ds, art = data
    cfg = PolicyConfig(**SMALL)
    b = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=2, precision="bf16")
    b.set_member(0, artifact=art, config=cfg, seed=0)
    b.set_member(1, artifact=art, config=cfg, seed=1)
    losses = [b.update() for _ in range(20)]
    assert all(np.isfinite(x.critic).all() and np.isfinite(x.actor).all() for x in losses)
    assert b.actor.dtype == torch.float32 and b.critic.dtype == torch.float32


def test_members_may_use_different_artifacts_of_one_architecture(data: tuple[Any, CVAEArtifact]) -> None:
    ds, art = data
    other = fit_cvae(ds, CVAEConfig(fixed_steps=30, hidden_units=(32,), seed=5), progress=False)
    cfg = PolicyConfig(**SMALL)
    two = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=2)
    two.set_member(0, artifact=art, config=cfg, seed=0)
    two.set_member(1, artifact=other, config=cfg, seed=1)
    solo = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=1)
    solo.set_member(0, artifact=other, config=cfg, seed=1)
    for _ in range(15):
        two.update()
        solo.update()
    assert _max_diff(two.member_state(1)["policy"], solo.member_state(0)["policy"]) < 1e-6
    x = ds.observations[:20]
    np.testing.assert_allclose(two.export_member(1).predict(x), solo.predict(x)[0], atol=1e-6)
    wrong = fit_cvae(ds, CVAEConfig(fixed_steps=5, hidden_units=(16,)), progress=False)
    with pytest.raises(TrainingError, match="does not fit this batch"):
        two.set_member(0, artifact=wrong, config=cfg, seed=0)
