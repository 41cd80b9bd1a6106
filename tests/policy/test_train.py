"""Training loop: eval schedule, stop callback, NaN → NonFiniteLossError, checkpoints, coupled warm-up."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from autorl.data import OfflineDataset
from autorl.errors import NonFiniteLossError, TrainingError
from autorl.latent._artifact import CVAEArtifact
from autorl.policy import (
    CHECKPOINT_NAME,
    CoupledCVAEConfig,
    EvaluationConfig,
    EvaluationResult,
    PolicyConfig,
    evaluate_checkpoint,
    load_policy,
    train_policy,
)

TINY_EVAL = EvaluationConfig(n_seeds=2, n_episodes=1, vectorization="sync", n_envs=2)


def test_periodic_evaluation_schedule_and_result(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> None:
    seen: list[tuple[int, EvaluationResult]] = []
    r = train_policy(
        reach_dataset,
        latent=artifact,
        steps=10,
        eval_every=4,
        evaluation=TINY_EVAL,
        callback=lambda step, res: seen.append((step, res)) and None,
        config=small_config,
    )
    assert [s for s, _ in seen] == [4, 8, 10]  # every 4 policy steps, plus the final one
    assert [e.policy_step for e in r.evaluations] == [4, 8, 10]
    assert r.final_eval is seen[-1][1]
    assert r.stop_reason == "steps" and r.steps == 10
    assert r.seconds >= r.policy_seconds + r.eval_seconds > 0
    assert r.eval_seconds > 0 and r.policy_seconds > 0 and r.warmup_seconds == 0
    assert r.checkpoint is None
    assert set(r.evaluations[0].losses) == {"loss/critic", "loss/actor"}
    d = r.to_dict()
    for key in ("steps", "seconds", "checkpoint", "final_eval", "policy_seconds", "eval_seconds", "evaluations"):
        assert key in d
    assert d["final_eval"]["n_seeds"] == 2
    json.dumps(d)


def test_callback_can_stop_training(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> None:
    r = train_policy(
        reach_dataset,
        latent=artifact,
        steps=50,
        eval_every=5,
        evaluation=TINY_EVAL,
        callback=lambda step, res: step >= 10,
        config=small_config,
    )
    assert r.stop_reason == "callback"
    assert r.policy_steps == r.steps == 10
    assert [e.policy_step for e in r.evaluations] == [5, 10]


def test_non_finite_loss_raises_a_typed_error(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> None:
    huge = dataclasses.replace(reach_dataset, rewards=np.full_like(reach_dataset.rewards, 1e30))
    with pytest.raises(NonFiniteLossError, match=r"loss/critic became (inf|nan) at gradient step"):
        train_policy(huge, latent=artifact, steps=20, config=small_config, final_eval=False)


def test_checkpoint_round_trip(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    r = train_policy(
        reach_dataset, latent=artifact, steps=12, eval_every=6, evaluation=TINY_EVAL, out_dir=out, config=small_config
    )
    assert r.checkpoint == str(out / CHECKPOINT_NAME)
    with zipfile.ZipFile(r.checkpoint) as zf:
        assert sorted(zf.namelist()) == ["model.pt", "policy.json"]
        meta = json.loads(zf.read("policy.json"))
    assert meta["mode"] == "decoupled" and meta["policy_steps"] == 12 and meta["cvae_key"] == artifact.key
    assert meta["dataset_fingerprint"] == reach_dataset.fingerprint()
    assert json.loads((out / "train.json").read_text())["checkpoint"] == r.checkpoint

    policy = load_policy(out)  # the directory works too
    assert policy.info.config == small_config and policy.info.grad_step == 12
    assert not policy.learner.vae_parameters_trainable()
    x = reach_dataset.observations[:7]
    np.testing.assert_array_equal(policy(x), load_policy(r.checkpoint).predict(x))
    again = evaluate_checkpoint(r.checkpoint, evaluation=TINY_EVAL)
    assert r.final_eval is not None
    np.testing.assert_array_equal(again.episode_rewards, r.final_eval.episode_rewards)


def test_bad_checkpoints_are_typed_errors(tmp_path: Path) -> None:
    with pytest.raises(TrainingError, match="no such checkpoint"):
        load_policy(tmp_path / "missing.zip")
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(TrainingError, match="not a readable autorl policy checkpoint"):
        load_policy(bad)


def test_coupled_baseline_warms_up_then_trains(reach_dataset: OfflineDataset, small_config: PolicyConfig) -> None:
    seen: list[int] = []
    r = train_policy(
        reach_dataset,
        latent=CoupledCVAEConfig(hidden_units=(32, 32)),
        steps=12,
        eval_every=3,
        evaluation=TINY_EVAL,
        callback=lambda step, res: seen.append(step) and None,
        config=small_config,
        final_eval=True,
    )
    assert r.mode == "coupled" and r.cvae_key is None
    assert (r.warmup_steps, r.policy_steps, r.steps) == (6, 6, 12)
    assert seen == [3, 6]  # policy steps: evaluation starts after the warm-up
    assert [e.step for e in r.evaluations] == [9, 12]
    assert r.warmup_seconds > 0


def test_coupled_warmup_trains_the_vae(reach_dataset: OfflineDataset, small_config: PolicyConfig) -> None:
    from autorl.policy import build_coupled
    from autorl.policy._d3rlpy import TransitionSampler

    learner = build_coupled(
        small_config, CoupledCVAEConfig(hidden_units=(32,)), observation_size=16, action_size=4, total_steps=6
    )
    before = learner.vae_state()
    sampler = TransitionSampler(reach_dataset, batch_size=16, rng=np.random.default_rng(0))
    assert set(learner.update(sampler.sample())) == {"loss/vae"}
    after = learner.vae_state()
    assert any(not np.array_equal(before["decoder"][k], after["decoder"][k]) for k in before["decoder"])


def test_bad_arguments(reach_dataset: OfflineDataset, artifact: CVAEArtifact) -> None:
    with pytest.raises(TrainingError, match="steps must be a positive integer"):
        train_policy(reach_dataset, latent=artifact, steps=0)
    with pytest.raises(TrainingError, match="latent must be"):
        train_policy(reach_dataset, latent="abc", steps=1)  # type: ignore[arg-type]


def test_train_policy_end_to_end_keeps_the_vae_frozen(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> None:
    result = train_policy(reach_dataset, latent=artifact, steps=10, config=small_config, final_eval=False)
    assert result.mode == "decoupled" and result.steps == result.policy_steps == 10 and result.warmup_steps == 0
    assert result.cvae_key == artifact.key


# -- exported policies: d3rlpy's .d3 ---------------------------------------------------------------
def test_load_d3_rebuilds_the_saved_decoupled_learner(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig, tmp_path: Path
) -> None:
    import d3rlpy
    import torch

    from autorl.policy._d3rlpy import load_d3

    r = train_policy(reach_dataset, latent=artifact, steps=12, config=small_config, final_eval=False)
    assert r.learner is not None
    r.learner.save_d3(tmp_path / "p.d3")
    loaded = load_d3(tmp_path / "p.d3")
    assert loaded.mode == "decoupled" and loaded.architecture == r.learner.architecture and loaded.warmup_steps == 0
    for name, state in r.learner.actor_critic_state().items():
        for k, v in state.items():
            assert torch.equal(loaded.actor_critic_state()[name][k], v)
    x = reach_dataset.observations[:9] * 10.0
    np.testing.assert_array_equal(loaded.predict(x), r.learner.predict(x))
    assert not loaded.vae_parameters_trainable()  # frozen again
    decoder = loaded.algo.impl.modules.vae_decoder
    raw = decoder(torch.as_tensor(x, dtype=torch.float32), torch.full((9, 8), 50.0))
    assert float(raw.abs().max()) <= 1.0  # the decoder clamp (a hook, not a weight) is restored
    stock = d3rlpy.load_learnable(str(tmp_path / "p.d3"))  # the file stays d3rlpy's own
    np.testing.assert_allclose(np.clip(stock.predict(x), -1, 1), loaded.predict(x), atol=1e-6)


def test_load_d3_of_the_coupled_baseline(
    reach_dataset: OfflineDataset, small_config: PolicyConfig, tmp_path: Path
) -> None:
    from autorl.policy._d3rlpy import load_d3

    r = train_policy(reach_dataset, latent=CoupledCVAEConfig(), steps=8, config=small_config, final_eval=False)
    assert r.learner is not None
    r.learner.save_d3(tmp_path / "c.d3")
    loaded = load_d3(tmp_path / "c.d3")
    assert loaded.mode == "coupled" and loaded.warmup_steps == 4
    x = reach_dataset.observations[:5]
    np.testing.assert_array_equal(loaded.predict(x), r.learner.predict(x))


def test_load_d3_refuses_anything_but_plain_data(tmp_path: Path) -> None:
    import os
    import pickle
    import shlex

    from autorl.policy._d3rlpy import load_d3

    marker = tmp_path / "pwned"

    class RunsCode:
        def __reduce__(self) -> tuple[object, ...]:
            return (os.system, (f"touch {shlex.quote(str(marker))}",))

    evil = tmp_path / "evil.d3"
    evil.write_bytes(pickle.dumps({"config": "{}", "torch": b"", "version": RunsCode()}))
    with pytest.raises(
        TrainingError, match=r"evil.d3: not a d3rlpy .d3 file of plain data \(refusing to load posix.system\)"
    ):
        load_d3(evil)
    assert not marker.exists()
    cases = {
        "missing.d3": (None, "no such .d3 file"),
        "garbage.d3": (b"not a pickle", "not a d3rlpy .d3 file of plain data"),
        "list.d3": (pickle.dumps([1, 2]), "expected a dict with 'config' and 'torch'"),
        "config.d3": (pickle.dumps({"config": "{nope", "torch": b""}), "unreadable d3rlpy config"),
    }
    for name, (data, problem) in cases.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        with pytest.raises(TrainingError, match=problem):
            load_d3(tmp_path / name)


def test_load_d3_refuses_another_algorithm(tmp_path: Path) -> None:
    import d3rlpy

    from autorl.policy._d3rlpy import load_d3

    bc = d3rlpy.algos.BCConfig().create(device="cpu:0")
    bc.create_impl((16,), 4)
    bc.save(str(tmp_path / "bc.d3"))
    with pytest.raises(TrainingError, match=r"bc.d3: holds a BCConfig, not a PLAS"):
        load_d3(tmp_path / "bc.d3")


def test_load_policy_and_evaluate_checkpoint_read_an_exported_d3(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig, tmp_path: Path
) -> None:
    from autorl.policy._checkpoint import D3_NAME, MODEL_CARD_NAME

    r = train_policy(reach_dataset, latent=artifact, steps=6, config=small_config, evaluation=TINY_EVAL)
    assert r.learner is not None and r.final_eval is not None
    out = tmp_path / "export"
    out.mkdir()
    r.learner.save_d3(out / D3_NAME)
    bare = load_policy(out / D3_NAME)
    assert bare.info.format == "d3" and bare.info.task is None and bare.info.config is None
    with pytest.raises(TrainingError, match="does not record its task"):
        evaluate_checkpoint(out / D3_NAME, evaluation=TINY_EVAL)
    with_task = evaluate_checkpoint(out / D3_NAME, task="FetchReachDense", evaluation=TINY_EVAL)
    np.testing.assert_array_equal(with_task.episode_rewards, r.final_eval.episode_rewards)
    with pytest.raises(TrainingError, match="state width"):
        evaluate_checkpoint(out / D3_NAME, task="FetchPushDense", evaluation=TINY_EVAL)
    card = {
        "task": "FetchReachDense",
        "policy": {"config": small_config.to_dict(), "policy_steps": 6, "seed": 3},
        "cvae": {"key": artifact.key},
        "dataset": {"fingerprint": "abc"},
        "files": {"policy": D3_NAME},
    }
    (out / MODEL_CARD_NAME).write_text(json.dumps(card))
    policy = load_policy(out)  # the export directory works too
    assert policy.info.task == "FetchReachDense" and policy.info.config == small_config
    assert (policy.info.cvae_key, policy.info.seed, policy.info.policy_steps) == (artifact.key, 3, 6)
    again = evaluate_checkpoint(out, evaluation=TINY_EVAL)
    np.testing.assert_array_equal(again.episode_rewards, r.final_eval.episode_rewards)
    (out / MODEL_CARD_NAME).write_text(json.dumps({**card, "files": {"policy": "other.d3"}}))
    assert load_policy(out / D3_NAME).info.task is None  # a card about another file is not this one's
    (out / MODEL_CARD_NAME).write_text(json.dumps({**card, "policy": {"config": {"nope": 1}}}))
    with pytest.raises(TrainingError, match="malformed model card"):
        load_policy(out / D3_NAME)
