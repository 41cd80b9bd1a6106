"""The CVAE artifact: what the latent stage produces and the policy stage consumes.

This module is the contract between ``autorl.latent`` and ``autorl.policy`` (DESIGN.md §3,
"CVAE artifact"): the weights are ``state_dict``s of d3rlpy's own ``VAEEncoder`` /
``VAEDecoder`` as built by ``d3rlpy.models.builders.create_vae_encoder`` /
``create_vae_decoder`` with the arguments d3rlpy's PLAS uses (``latent_size = 2 *
action_size``, ``min_logstd=-4.0``, ``max_logstd=15.0``, the imitator encoder factory a
``VectorEncoderFactory(hidden_units, activation)``), so they load straight into
``PLAS.impl.modules.vae_encoder`` / ``vae_decoder``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import torch

__all__ = ["CVAEArchitecture", "CVAEArtifact"]


@dataclass(frozen=True, kw_only=True)
class CVAEArchitecture:
    """Shapes that the weights depend on; must match the policy's PLAS to load."""

    observation_size: int
    """Width of the flat state."""
    action_size: int
    """Width of the action."""
    latent_size: int
    """Latent width; d3rlpy's PLAS hard-codes ``2 * action_size``."""
    hidden_units: tuple[int, ...] = (256, 256)
    """Hidden layers of the imitator encoder factory (d3rlpy's default ``[256, 256]``)."""
    activation: str = "relu"
    """Activation of the imitator encoder factory."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "observation_size": self.observation_size,
            "action_size": self.action_size,
            "latent_size": self.latent_size,
            "hidden_units": list(self.hidden_units),
            "activation": self.activation,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CVAEArchitecture:
        return cls(
            observation_size=int(data["observation_size"]),
            action_size=int(data["action_size"]),
            latent_size=int(data["latent_size"]),
            hidden_units=tuple(int(h) for h in data["hidden_units"]),
            activation=str(data["activation"]),
        )

    def differences(self, other: CVAEArchitecture) -> list[str]:
        """Human-readable ``field: ours != theirs`` lines (empty when equal)."""
        a, b = self.to_dict(), other.to_dict()
        return [f"{k}: {a[k]!r} != {b[k]!r}" for k in a if a[k] != b[k]]


@dataclass(frozen=True, kw_only=True, eq=False)
class CVAEArtifact:
    """A trained, frozen latent space: weights plus the record of how it was trained."""

    key: str
    """Content-addressed registry key (sha256 hex)."""
    architecture: CVAEArchitecture
    encoder_state: dict[str, torch.Tensor]
    """``state_dict`` of d3rlpy's ``VAEEncoder``."""
    decoder_state: dict[str, torch.Tensor]
    """``state_dict`` of d3rlpy's ``VAEDecoder``."""
    metadata: dict[str, Any] = field(default_factory=dict)
    """steps, seconds, loss history, plateau checks, stop_reason, final losses, versions, spec."""
    recon_history: npt.NDArray[np.float32] | None = None
    """Reconstruction loss of every update, in order (``metadata["loss_history"]`` holds block means)."""
    kl_history: npt.NDArray[np.float32] | None = None
    """KL term of every update, in order."""

    # -- convenience views of the metadata ------------------------------------------------
    @property
    def steps(self) -> int:
        """Updates trained."""
        return int(self.metadata.get("steps", 0))

    @property
    def seconds(self) -> float:
        """Wall seconds the training took (the cost a reuse saves)."""
        return float(self.metadata.get("seconds", 0.0))

    @property
    def stop_reason(self) -> str:
        """``plateau``, ``max_steps`` or ``fixed``."""
        return str(self.metadata.get("stop_reason", ""))

    @property
    def final_recon_loss(self) -> float:
        """Mean reconstruction loss over the last window (or all updates when fewer)."""
        return float(self.metadata.get("final_recon_loss", float("nan")))

    @property
    def final_kl_loss(self) -> float:
        """Mean KL term over the last window (or all updates when fewer)."""
        return float(self.metadata.get("final_kl_loss", float("nan")))
