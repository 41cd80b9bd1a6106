"""The latent stage's one door into d3rlpy's torch internals.

Everything that knows how d3rlpy builds, optimises or scores its CVAE lives here, so a d3rlpy
upgrade is checked in one place (DESIGN.md §1):

* :func:`build_vae` calls ``d3rlpy.models.builders.create_vae_encoder`` /
  ``create_vae_decoder`` with exactly the arguments of ``PLAS.inner_create_impl`` (latent size
  ``2 * action_size``, ``min_logstd=-4.0``, ``max_logstd=15.0``, the imitator
  ``VectorEncoderFactory``), so the ``state_dict``s load straight into
  ``PLAS.impl.modules.vae_encoder`` / ``vae_decoder``;
* :func:`make_vae_optimizer` builds the CVAE's *own* optimiser from the imitator settings.
  d3rlpy 2.8's PLAS builds ``vae_optim`` from ``critic_optim_factory`` (a copy-paste slip), so
  its ``imitator_optim_factory`` is silently ignored; we honour it;
* :func:`vae_losses` replicates ``d3rlpy.models.torch.compute_vae_error`` op for op (same
  random draws, same result: MSE reconstruction + β·KL) but returns the two terms separately;
* :func:`plas_imitator_kwargs` maps a :class:`CVAEConfig` onto ``PLASConfig`` fields, for the
  policy stage's coupled baseline and for benchmarks.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch.distributions import Normal, kl_divergence

from autorl.latent._artifact import CVAEArchitecture
from autorl.latent._config import CVAEConfig

__all__ = [
    "PLAS_MAX_LOGSTD",
    "PLAS_MIN_LOGSTD",
    "build_vae",
    "d3rlpy_version",
    "decode",
    "encoder_factory",
    "make_vae_optimizer",
    "optimizer_factory",
    "plas_imitator_kwargs",
    "vae_losses",
]

PLAS_MIN_LOGSTD = -4.0
"""``min_logstd`` d3rlpy's PLAS passes to ``create_vae_encoder``."""
PLAS_MAX_LOGSTD = 15.0
"""``max_logstd`` d3rlpy's PLAS passes to ``create_vae_encoder``."""


def d3rlpy_version() -> str:
    import d3rlpy

    return str(d3rlpy.__version__)


def encoder_factory(config: CVAEConfig | CVAEArchitecture) -> Any:
    """The imitator ``VectorEncoderFactory(hidden_units, activation)``."""
    from d3rlpy.models.encoders import VectorEncoderFactory

    return VectorEncoderFactory(hidden_units=list(config.hidden_units), activation=config.activation)


def optimizer_factory(config: CVAEConfig) -> Any:
    """The d3rlpy ``OptimizerFactory`` named by ``config.optimizer`` with its kwargs."""
    from d3rlpy.optimizers import AdamFactory, AdamWFactory, RMSpropFactory, SGDFactory

    classes = {"adam": AdamFactory, "adam_w": AdamWFactory, "sgd": SGDFactory, "rmsprop": RMSpropFactory}
    kwargs = dict(config.optimizer_kwargs)
    if "betas" in kwargs:
        kwargs["betas"] = tuple(float(b) for b in kwargs["betas"])
    return classes[config.optimizer](**kwargs)


def build_vae(architecture: CVAEArchitecture, *, device: str = "cpu") -> tuple[torch.nn.Module, torch.nn.Module]:
    """d3rlpy ``VAEEncoder`` and ``VAEDecoder`` exactly as ``PLAS.inner_create_impl`` builds them.

    Weights are initialised from torch's global RNG; seed it (or fork it) before calling.
    """
    from d3rlpy.models.builders import create_vae_decoder, create_vae_encoder

    if architecture.latent_size != 2 * architecture.action_size:
        raise ValueError(
            f"latent_size {architecture.latent_size} != 2 * action_size; d3rlpy's PLAS could not load these weights"
        )
    factory = encoder_factory(architecture)
    obs_shape = (architecture.observation_size,)
    encoder = create_vae_encoder(
        observation_shape=obs_shape,
        action_size=architecture.action_size,
        latent_size=architecture.latent_size,
        min_logstd=PLAS_MIN_LOGSTD,
        max_logstd=PLAS_MAX_LOGSTD,
        encoder_factory=factory,
        device=device,
        enable_ddp=False,
    )
    decoder = create_vae_decoder(
        observation_shape=obs_shape,
        action_size=architecture.action_size,
        latent_size=architecture.latent_size,
        encoder_factory=factory,
        device=device,
        enable_ddp=False,
    )
    return encoder, decoder


def make_vae_optimizer(config: CVAEConfig, encoder: torch.nn.Module, decoder: torch.nn.Module) -> Any:
    """The CVAE's own ``OptimizerWrapper``, built from the *imitator* settings.

    Same call as PLAS's ``vae_optim`` (encoder then decoder modules, ``compiled=False``) but
    from ``config.optimizer``/``optimizer_kwargs``, not from the critic's factory.
    """
    named = list(encoder.named_modules()) + list(decoder.named_modules())
    return optimizer_factory(config).create(named, lr=float(config.learning_rate), compiled=False)


def vae_losses(
    encoder: torch.nn.Module,
    decoder: torch.nn.Module,
    observations: torch.Tensor,
    actions: torch.Tensor,
    beta: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, reconstruction, KL) of one batch, as ``compute_vae_error`` computes them.

    ``loss = mse(decoder(s, z), a) + beta * KL(q(z|s,a) || N(0, 1))`` with ``z`` drawn by
    ``rsample`` (one draw from torch's global RNG, as in d3rlpy).
    """
    dist = encoder(observations, actions)
    kl = kl_divergence(dist, Normal(0.0, 1.0)).mean()
    y = decoder(observations, dist.rsample())
    recon = F.mse_loss(y, actions)
    loss = recon + beta * kl
    return loss, recon, kl


def decode(decoder: torch.nn.Module, observations: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
    """The decoder's action for (s, z), the call PLAS's actor makes (``vae_decoder(x, z)``)."""
    out = decoder(observations, latent)
    assert isinstance(out, torch.Tensor)
    return out


def plas_imitator_kwargs(config: CVAEConfig) -> dict[str, Any]:
    """``PLASConfig`` keyword arguments that carry this config's CVAE settings.

    Note that stock d3rlpy PLAS ignores ``imitator_optim_factory`` (see module docstring); to
    reproduce our optimiser in a coupled run the caller must also set
    ``critic_optim_factory`` or patch ``vae_optim``.
    """
    return {
        "imitator_learning_rate": float(config.learning_rate),
        "imitator_optim_factory": optimizer_factory(config),
        "imitator_encoder_factory": encoder_factory(config),
        "batch_size": config.batch_size,
        "beta": float(config.beta),
    }
