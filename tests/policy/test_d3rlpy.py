"""The d3rlpy adapter (autorl.policy._d3rlpy): the config mapping and decoupled PLAS.

CONVENTIONS.md habit 4: every PolicyConfig field, set to a non-default value, reaches the built PLAS.
The checks read the *built* modules and optimisers (not only d3rlpy's config object), which
is what catches the bug class of d3rlpy 2.8.1's PLAS building its VAE optimiser from the
critic's factory. Adding a PolicyConfig field without a check here fails
``test_every_field_has_a_check``.

Decoupled PLAS (Algorithm 2, line 15): the artifact's ψ* is loaded, frozen and never updated.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import pytest
import torch
from torch import nn

from autorl.data import OfflineDataset
from autorl.errors import TrainingError
from autorl.latent._artifact import CVAEArtifact
from autorl.policy import (
    CoupledCVAEConfig,
    PolicyConfig,
    build_coupled,
    build_decoupled,
    expected_architecture,
    to_plas_config,
    train_policy,
)
from autorl.policy._d3rlpy import PLASLearner, TransitionSampler
from tests.policy.policy_helpers import make_artifact

NON_DEFAULT: dict[str, Any] = {
    "actor_learning_rate": 3e-4,
    "critic_learning_rate": 2e-3,
    "batch_size": 64,
    "gamma": 0.95,
    "tau": 0.01,
    "n_critics": 3,
    "lam": 0.9,
    "actor_hidden_size": 48,
    "actor_hidden_layers": 3,
    "critic_hidden_size": 40,
    "critic_hidden_layers": 1,
    "activation": "tanh",
    "critic_layer_norm": True,
    "optimizer": "adamw",
    "adam_beta1": 0.8,
    "adam_beta2": 0.99,
    "adam_eps": 1e-6,
    "actor_weight_decay": 1e-3,
    "critic_weight_decay": 2e-3,
    "clip_grad_norm": 5.0,
}

COUPLED_NON_DEFAULT: dict[str, Any] = {
    "warmup_fraction": 0.25,
    "warmup_steps": 7,
    "hidden_units": (24, 24, 24),
    "activation": "swish",
    "learning_rate": 5e-4,
    "beta": 0.1,
}


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module._encoder.modules() if isinstance(m, nn.Linear)]


def _group(optim_wrapper: Any) -> dict[str, Any]:
    groups = optim_wrapper.optim.param_groups
    assert len(groups) == 1
    return dict(groups[0])


def _modules(learner: PLASLearner) -> Any:
    return learner.algo.impl.modules


def _impl(learner: PLASLearner) -> Any:
    return learner.algo.impl


CHECKS: dict[str, Callable[[PLASLearner], Any]] = {
    "actor_learning_rate": lambda p: _group(_modules(p).actor_optim)["lr"],
    "critic_learning_rate": lambda p: _group(_modules(p).critic_optim)["lr"],
    "batch_size": lambda p: p.algo.batch_size,
    "gamma": lambda p: _impl(p)._gamma,
    "tau": lambda p: _impl(p)._tau,
    "n_critics": lambda p: len(_modules(p).q_funcs),
    "lam": lambda p: _impl(p)._lam,
    "actor_hidden_size": lambda p: _linears(_modules(p).policy)[0].out_features,
    "actor_hidden_layers": lambda p: len(_linears(_modules(p).policy)),
    "critic_hidden_size": lambda p: _linears(_modules(p).q_funcs[0])[0].out_features,
    "critic_hidden_layers": lambda p: len(_linears(_modules(p).q_funcs[0])),
    "activation": lambda p: {nn.Tanh: "tanh", nn.ReLU: "relu"}.get(
        type(_modules(p).policy._encoder._layers[1]), "other"
    ),
    "critic_layer_norm": lambda p: any(isinstance(m, nn.LayerNorm) for m in _modules(p).q_funcs.modules()),
    "optimizer": lambda p: "adamw" if isinstance(_modules(p).critic_optim.optim, torch.optim.AdamW) else "adam",
    "adam_beta1": lambda p: _group(_modules(p).actor_optim)["betas"][0],
    "adam_beta2": lambda p: _group(_modules(p).critic_optim)["betas"][1],
    "adam_eps": lambda p: _group(_modules(p).actor_optim)["eps"],
    "actor_weight_decay": lambda p: _group(_modules(p).actor_optim)["weight_decay"],
    "critic_weight_decay": lambda p: _group(_modules(p).critic_optim)["weight_decay"],
    "clip_grad_norm": lambda p: _modules(p).critic_optim._clip_grad_norm,
}


def test_every_field_has_a_check_and_a_non_default_value() -> None:
    names = {f.name for f in dataclasses.fields(PolicyConfig)}
    assert set(CHECKS) == names
    assert set(NON_DEFAULT) == names
    defaults = PolicyConfig()
    for name, value in NON_DEFAULT.items():
        assert getattr(defaults, name) != value, name
    coupled_names = {f.name for f in dataclasses.fields(CoupledCVAEConfig)}
    assert set(COUPLED_NON_DEFAULT) == coupled_names


@pytest.fixture(scope="module")
def built() -> PLASLearner:
    return build_coupled(
        PolicyConfig(**NON_DEFAULT),
        CoupledCVAEConfig(**COUPLED_NON_DEFAULT),
        observation_size=16,
        action_size=4,
        total_steps=100,
    )


@pytest.mark.parametrize("name", sorted(NON_DEFAULT))
def test_field_reaches_the_built_plas(built: PLASLearner, name: str) -> None:
    got = CHECKS[name](built)
    assert got == pytest.approx(NON_DEFAULT[name]) if isinstance(got, float) else got == NON_DEFAULT[name]


def test_both_optimisers_carry_the_shared_settings(built: PLASLearner) -> None:
    m = _modules(built)
    for wrapper in (m.actor_optim, m.critic_optim):
        assert isinstance(wrapper.optim, torch.optim.AdamW)
        g = _group(wrapper)
        assert g["betas"] == (0.8, 0.99)
        assert g["eps"] == 1e-6
        assert wrapper._clip_grad_norm == 5.0


def test_coupled_cvae_settings_reach_the_built_plas(built: PLASLearner) -> None:
    m, impl = _modules(built), _impl(built)
    assert impl._warmup_steps == 7  # warmup_steps overrides warmup_fraction
    assert impl._beta == 0.1
    assert _group(m.vae_optim)["lr"] == 5e-4
    for vae in (m.vae_encoder, m.vae_decoder):
        assert [lin.out_features for lin in _linears(vae)] == [24, 24, 24]
        assert type(vae._encoder._layers[1]).__name__ == "Swish"
    assert built.architecture.hidden_units == (24, 24, 24)
    assert built.architecture.activation == "swish"
    # d3rlpy 2.8.1 quirk, kept for the stock baseline: the VAE optimiser is the critic's factory
    assert isinstance(m.vae_optim.optim, torch.optim.AdamW)
    assert _group(m.vae_optim)["weight_decay"] == 2e-3


def test_warmup_fraction_is_used_without_warmup_steps() -> None:
    learner = build_coupled(
        PolicyConfig(batch_size=8, actor_hidden_size=8, critic_hidden_size=8),
        CoupledCVAEConfig(warmup_fraction=0.25, hidden_units=(8,)),
        observation_size=16,
        action_size=4,
        total_steps=100,
    )
    assert _impl(learner)._warmup_steps == 25 == learner.warmup_steps


def test_mapping_sets_no_scalers_and_the_latent_size_is_twice_the_action() -> None:
    arch = expected_architecture(observation_size=16, action_size=4, hidden_units=(16,))
    cfg = to_plas_config(PolicyConfig(), architecture=arch)
    assert cfg.warmup_steps == 0 and cfg.imitator_learning_rate == 0.0
    assert cfg.observation_scaler is None and cfg.action_scaler is None and cfg.reward_scaler is None
    assert arch.latent_size == 8


# -- decoupled PLAS (Algorithm 2, line 15) --------------------------------------------------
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
