"""d3rlpy compatibility (autorl.latent._d3rlpy): artifacts load into PLAS, losses and optimisers match."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from autorl.data import OfflineDataset
from autorl.latent import CVAEConfig, fit_cvae
from autorl.latent._config import OPTIMIZER_KWARGS
from autorl.latent._d3rlpy import build_vae, make_vae_optimizer, optimizer_factory, plas_imitator_kwargs, vae_losses
from autorl.latent._payload import decode_artifact, encode_artifact
from tests.latent.latent_helpers import TINY


def test_artifact_loads_into_a_fresh_d3rlpy_plas_with_identical_decoder_outputs(ds: OfflineDataset) -> None:
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory

    cfg = CVAEConfig(fixed_steps=40, hidden_units=(32, 32), activation="tanh", batch_size=16)
    art = decode_artifact(encode_artifact(fit_cvae(ds, cfg, progress=False)))
    plas = d3rlpy.algos.PLASConfig(
        imitator_encoder_factory=VectorEncoderFactory(hidden_units=[32, 32], activation="tanh"),
        warmup_steps=0,
    ).create(device="cpu")
    plas.build_with_dataset(ds.to_d3rlpy())
    plas.impl.modules.vae_encoder.load_state_dict(art.encoder_state)  # strict: same names and shapes
    plas.impl.modules.vae_decoder.load_state_dict(art.decoder_state)

    # the trained CVAE, rebuilt from its weights with our adapter
    encoder, decoder = build_vae(art.architecture)
    encoder.load_state_dict(art.encoder_state)
    decoder.load_state_dict(art.decoder_state)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(64, art.architecture.observation_size, generator=g)
    z = 2.0 * torch.tanh(torch.randn(64, art.architecture.latent_size, generator=g))
    act = torch.rand(64, art.architecture.action_size, generator=g) * 2 - 1
    with torch.no_grad():
        ours = decoder(obs, z)
        theirs = plas.impl.modules.vae_decoder(obs, z)
        assert torch.equal(ours, theirs)
        assert torch.equal(encoder(obs, act).mean, plas.impl.modules.vae_encoder(obs, act).mean)
    # and PLAS's own decoding path (actor → 2·tanh → decoder) runs on these weights
    assert plas.predict(obs.numpy()[:4]).shape == (4, art.architecture.action_size)


def test_vae_losses_replicate_d3rlpy_compute_vae_error(ds: OfflineDataset) -> None:
    from d3rlpy.models.torch import compute_vae_error

    cfg = CVAEConfig(**TINY)
    from autorl.latent._key import architecture_for

    arch = architecture_for(cfg, observation_size=16, action_size=4)
    torch.manual_seed(0)
    encoder, decoder = build_vae(arch)
    obs = torch.as_tensor(ds.observations[:32])
    act = torch.as_tensor(ds.actions[:32])
    torch.manual_seed(5)
    with torch.no_grad():
        theirs = compute_vae_error(encoder, decoder, obs, act, beta=0.5)
    torch.manual_seed(5)
    with torch.no_grad():
        loss, recon, kl = vae_losses(encoder, decoder, obs, act, 0.5)
    assert torch.equal(loss, theirs)
    assert math.isclose(loss.item(), recon.item() + 0.5 * kl.item(), rel_tol=1e-6)


@pytest.mark.parametrize(
    ("name", "kwargs", "torch_cls", "expect"),
    [
        ("adam", {"betas": [0.8, 0.95], "eps": 1e-6, "weight_decay": 0.01, "amsgrad": True}, "Adam", {"amsgrad": True}),
        ("adam_w", {"weight_decay": 0.2}, "AdamW", {"weight_decay": 0.2}),
        ("sgd", {"momentum": 0.9, "nesterov": True}, "SGD", {"momentum": 0.9, "nesterov": True}),
        ("rmsprop", {"alpha": 0.9, "centered": False}, "RMSprop", {"alpha": 0.9, "centered": False}),
    ],
)
def test_cvae_optimiser_honours_every_imitator_setting(
    name: str, kwargs: dict[str, object], torch_cls: str, expect: dict[str, object]
) -> None:
    # CONVENTIONS habit 4: set fields to non-default values and check the built object has them
    from autorl.latent._key import architecture_for

    cfg = CVAEConfig(learning_rate=3e-3, optimizer=name, optimizer_kwargs=kwargs, **TINY)
    encoder, decoder = build_vae(architecture_for(cfg, observation_size=16, action_size=4))
    wrapper = make_vae_optimizer(cfg, encoder, decoder)
    opt = wrapper.optim
    assert type(opt).__name__ == torch_cls
    group = opt.param_groups[0]
    assert group["lr"] == 3e-3
    for k, v in expect.items():
        assert group[k] == v
    n_params = sum(1 for _ in encoder.parameters()) + sum(1 for _ in decoder.parameters())
    assert len(group["params"]) == n_params  # encoder and decoder, nothing else


def test_clip_grad_norm_is_passed_through() -> None:
    cfg = CVAEConfig(optimizer_kwargs={"clip_grad_norm": 1.5}, **TINY)
    assert optimizer_factory(cfg).clip_grad_norm == 1.5


def test_optimizer_kwarg_table_matches_d3rlpy_factories() -> None:
    from d3rlpy.optimizers import AdamFactory, AdamWFactory, RMSpropFactory, SGDFactory

    classes = {"adam": AdamFactory, "adam_w": AdamWFactory, "sgd": SGDFactory, "rmsprop": RMSpropFactory}
    for name, cls in classes.items():
        assert cls.get_type() == name
        fields = {f.name for f in dataclasses.fields(cls)} - {"lr_scheduler_factory"}
        assert fields == set(OPTIMIZER_KWARGS[name]), name


def test_plas_imitator_kwargs_build_a_plas_with_our_settings() -> None:
    import d3rlpy

    cfg = CVAEConfig(
        learning_rate=7e-4, optimizer="sgd", beta=0.3, batch_size=17, hidden_units=(12, 13), activation="gelu"
    )
    pc = d3rlpy.algos.PLASConfig(**plas_imitator_kwargs(cfg))
    assert pc.imitator_learning_rate == 7e-4
    assert pc.imitator_optim_factory.get_type() == "sgd"
    assert pc.imitator_encoder_factory.hidden_units == [12, 13]
    assert pc.imitator_encoder_factory.activation == "gelu"
    assert (pc.batch_size, pc.beta) == (17, 0.3)
