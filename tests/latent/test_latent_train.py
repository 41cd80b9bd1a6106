"""CVAE pre-training: stop reasons, history, determinism, d3rlpy compatibility."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from autorl.data import OfflineDataset, make_synthetic_dataset
from autorl.errors import NonFiniteLossError
from autorl.latent import CVAEArtifact, CVAEConfig, fit_cvae, replay_plateau
from autorl.latent._config import OPTIMIZER_KWARGS
from autorl.latent._d3rlpy import build_vae, make_vae_optimizer, optimizer_factory, plas_imitator_kwargs, vae_losses
from autorl.latent._payload import decode_artifact, encode_artifact

TINY = {"hidden_units": (16, 16), "batch_size": 32}


@pytest.fixture(scope="module")
def ds() -> OfflineDataset:
    return make_synthetic_dataset(n_episodes=12, seed=3)


def _same_weights(a: CVAEArtifact, b: CVAEArtifact) -> bool:
    return all(torch.equal(a.encoder_state[k], b.encoder_state[k]) for k in a.encoder_state) and all(
        torch.equal(a.decoder_state[k], b.decoder_state[k]) for k in a.decoder_state
    )


def test_fixed_mode_trains_exactly_n_steps(ds: OfflineDataset) -> None:
    art = fit_cvae(ds, CVAEConfig(fixed_steps=60, window=10, **TINY), progress=False)
    m = art.metadata
    assert (art.steps, art.stop_reason) == (60, "fixed")
    assert art.recon_history is not None and art.recon_history.shape == (60,)
    assert art.kl_history is not None and art.kl_history.shape == (60,)
    # checks are recorded (at 20, 30, …, 60) but never stop a fixed run
    assert [c["step"] for c in m["plateau_checks"]] == [20, 30, 40, 50, 60]
    # final losses: means over the last window W=10
    assert m["final_recon_loss"] == pytest.approx(float(np.mean(art.recon_history[-10:], dtype=np.float64)))
    assert m["final_kl_loss"] == pytest.approx(float(np.mean(art.kl_history[-10:], dtype=np.float64)))
    assert m["final_loss"] == pytest.approx(m["final_recon_loss"] + 0.5 * m["final_kl_loss"])
    assert set(m["versions"]) >= {"autorl", "torch", "d3rlpy"}
    assert m["seconds"] > 0 and m["key"] == art.key
    assert m["loss_history"]["every"] == 1 and len(m["loss_history"]["recon"]) == 60


def test_adaptive_stops_on_plateau_where_the_rule_says(ds: OfflineDataset) -> None:
    cfg = CVAEConfig(delta=0.05, window=25, patience=2, max_steps=5_000, **TINY)
    art = fit_cvae(ds, cfg, progress=False)
    assert art.stop_reason == "plateau"
    assert art.recon_history is not None
    # replaying the recorded per-step history through the rule stops at the same step
    det = replay_plateau(art.recon_history, delta=0.05, window=25, patience=2)
    assert det.stopped_at == art.steps == art.metadata["plateau_step"]
    assert art.steps % 25 == 0 and art.steps >= 3 * 25
    last = art.metadata["plateau_checks"][-1]
    assert last["step"] == art.steps and last["counter"] == 2


def test_adaptive_hits_max_steps(ds: OfflineDataset) -> None:
    art = fit_cvae(ds, CVAEConfig(delta=0.05, window=1_000, patience=2, max_steps=40, **TINY), progress=False)
    assert (art.steps, art.stop_reason, art.metadata["plateau_checks"]) == (40, "max_steps", [])


def test_deterministic_for_a_seed_on_cpu(ds: OfflineDataset) -> None:
    cfg = CVAEConfig(fixed_steps=30, seed=11, **TINY)
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    threads = torch.get_num_threads()
    a = fit_cvae(ds, cfg, progress=False, num_threads=1)
    # the caller's RNG and thread count are left as they were
    assert torch.equal(torch.random.get_rng_state(), before)
    assert torch.get_num_threads() == threads
    b = fit_cvae(ds, cfg, progress=False, num_threads=2)
    assert _same_weights(a, b)
    assert a.recon_history is not None and b.recon_history is not None
    np.testing.assert_array_equal(a.recon_history, b.recon_history)
    c = fit_cvae(ds, dataclasses.replace(cfg, seed=12), progress=False)
    assert not _same_weights(a, c)


def test_progress_bar_shows_steps_loss_and_delta(ds: OfflineDataset, capsys: pytest.CaptureFixture[str]) -> None:
    fit_cvae(ds, CVAEConfig(fixed_steps=200, window=50, **TINY), progress=True)
    err = capsys.readouterr().err
    assert "200/200" in err and "recon=" in err and "delta=" in err
    assert "plateau check @ 100: μ_prev=" in err and "Δ=" in err


def test_non_finite_loss_raises_with_the_step(ds: OfflineDataset) -> None:
    bad = dataclasses.replace(ds, observations=ds.observations * np.float32(1e30))
    with pytest.raises(NonFiniteLossError, match="step"):
        fit_cvae(bad, CVAEConfig(fixed_steps=50, learning_rate=1.0, optimizer="sgd", **TINY), progress=False)


def test_payload_roundtrip_is_plain_tensors(ds: OfflineDataset) -> None:
    art = fit_cvae(ds, CVAEConfig(fixed_steps=5, **TINY), progress=False)
    data = encode_artifact(art)
    # loadable with weights_only=True: no pickled objects inside
    import io

    obj = torch.load(io.BytesIO(data), weights_only=True)
    assert set(obj) >= {"encoder", "decoder", "metadata", "architecture", "history"}
    back = decode_artifact(data, expected_key=art.key)
    assert _same_weights(art, back)
    assert back.architecture == art.architecture
    assert back.metadata == art.metadata
    assert back.recon_history is not None and art.recon_history is not None
    np.testing.assert_array_equal(back.recon_history, art.recon_history)


# -- d3rlpy compatibility --------------------------------------------------------------------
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
