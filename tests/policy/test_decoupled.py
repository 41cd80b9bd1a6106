"""Decoupled PLAS (Algorithm 2, line 15): the artifact's ψ* is loaded, frozen and never updated."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from policy_helpers import make_artifact

from autorl.data import OfflineDataset
from autorl.errors import TrainingError
from autorl.latent._artifact import CVAEArtifact
from autorl.policy import PolicyConfig, build_decoupled, expected_architecture, train_policy
from autorl.policy._d3rlpy import TransitionSampler


def _build(artifact: CVAEArtifact, config: PolicyConfig):  # type: ignore[no-untyped-def]
    return build_decoupled(config, artifact, observation_size=16, action_size=4)


def _same(a: dict[str, dict[str, torch.Tensor]], b: dict[str, dict[str, torch.Tensor]]) -> bool:
    return a.keys() == b.keys() and all(
        a[m].keys() == b[m].keys() and all(torch.equal(a[m][k], b[m][k]) for k in a[m]) for m in a
    )


def test_training_leaves_the_vae_bit_identical_and_moves_actor_and_critic(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> None:
    import numpy as np

    learner = _build(artifact, small_config)
    vae_before = learner.vae_state()
    assert _same(vae_before, {"encoder": artifact.encoder_state, "decoder": artifact.decoder_state})
    ac_before = learner.actor_critic_state()
    sampler = TransitionSampler(reach_dataset, batch_size=small_config.batch_size, rng=np.random.default_rng(0))
    for _ in range(20):
        losses = learner.update(sampler.sample())
    assert set(losses) == {"loss/critic", "loss/actor"}  # no VAE update: warmup_steps = 0
    assert _same(learner.vae_state(), vae_before)
    ac_after = learner.actor_critic_state()
    for module in ("policy", "q_funcs"):
        assert any(not torch.equal(ac_before[module][k], ac_after[module][k]) for k in ac_before[module]), module


def test_train_policy_end_to_end_keeps_the_vae_frozen(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> None:
    result = train_policy(reach_dataset, latent=artifact, steps=10, config=small_config, final_eval=False)
    assert result.mode == "decoupled" and result.steps == result.policy_steps == 10 and result.warmup_steps == 0
    assert result.cvae_key == artifact.key


def test_vae_cannot_be_updated_even_if_gradients_come_back(
    reach_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> None:
    import numpy as np
    from d3rlpy.torch_utility import TorchMiniBatch

    learner = _build(artifact, small_config)
    assert not learner.vae_parameters_trainable()
    m = learner.algo.impl.modules
    assert all(len(g["params"]) == 0 for g in m.vae_optim.optim.param_groups)
    before = learner.vae_state()
    # d3rlpy's save_policy() calls modules.unfreeze(); the VAE optimiser must still hold nothing
    m.unfreeze()
    batch = TransitionSampler(reach_dataset, batch_size=16, rng=np.random.default_rng(1)).sample()
    torch_batch = TorchMiniBatch.from_batch(batch, gamma=0.99, compute_returns_to_go=False, device="cpu:0")
    learner.algo.impl.update_imitator(torch_batch)
    assert _same(learner.vae_state(), before)


def test_decoder_actions_are_clamped_to_the_action_space(artifact: CVAEArtifact, small_config: PolicyConfig) -> None:
    learner = _build(artifact, small_config)
    decoder = learner.algo.impl.modules.vae_decoder
    with torch.no_grad():
        # scale the output layer up so the raw (unsquashed) decoder output leaves [-1, 1]
        decoder._fc.weight.mul_(1000.0)
        x = torch.randn(64, 16)
        z = torch.randn(64, 8) * 2.0
        out = decoder(x, z)
        raw = decoder._fc(decoder._encoder(x, z))
    assert raw.abs().max() > 1.0
    assert out.min() >= -1.0 and out.max() <= 1.0
    assert torch.equal(out, raw.clamp(-1.0, 1.0))


def test_architecture_mismatch_lists_every_difference(
    push_dataset: OfflineDataset, artifact: CVAEArtifact, small_config: PolicyConfig
) -> None:
    with pytest.raises(TrainingError) as info:
        train_policy(push_dataset, latent=artifact, steps=1, config=small_config, final_eval=False)
    msg = str(info.value)
    assert "observation_size: 31 != 16" in msg
    assert artifact.key[:12] in msg
    expected = expected_architecture(observation_size=16, action_size=4, hidden_units=(64, 64), activation="tanh")
    with pytest.raises(TrainingError) as info:
        build_decoupled(small_config, artifact, observation_size=16, action_size=4, expected=expected)
    msg = str(info.value)
    assert "hidden_units: [64, 64] != [32, 32]" in msg
    assert "activation: 'tanh' != 'relu'" in msg
    assert "observation_size" not in msg


def test_weights_that_do_not_fit_the_declared_architecture_are_refused(small_config: PolicyConfig) -> None:
    real = make_artifact(hidden_units=(16, 16))
    liar = dataclasses.replace(real, architecture=make_artifact().architecture)  # declares (32, 32)
    with pytest.raises(TrainingError, match="encoder weights do not fit its declared architecture"):
        _build(liar, small_config)
