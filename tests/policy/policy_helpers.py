"""Helpers shared by the policy tests (imported as ``tests.policy.policy_helpers``)."""

from __future__ import annotations

import numpy as np

from autorl.latent._artifact import CVAEArchitecture, CVAEArtifact

HIDDEN = (32, 32)


def make_artifact(
    *, observation_size: int = 16, action_size: int = 4, hidden_units: tuple[int, ...] = HIDDEN, seed: int = 0
) -> CVAEArtifact:
    import torch
    from d3rlpy.models.builders import create_vae_decoder, create_vae_encoder
    from d3rlpy.models.encoders import VectorEncoderFactory

    torch.manual_seed(seed)
    factory = VectorEncoderFactory(hidden_units=list(hidden_units), activation="relu")
    latent = 2 * action_size
    encoder = create_vae_encoder(
        observation_shape=(observation_size,),
        action_size=action_size,
        latent_size=latent,
        min_logstd=-4.0,
        max_logstd=15.0,
        encoder_factory=factory,
        device="cpu:0",
        enable_ddp=False,
    )
    decoder = create_vae_decoder(
        observation_shape=(observation_size,),
        action_size=action_size,
        latent_size=latent,
        encoder_factory=factory,
        device="cpu:0",
        enable_ddp=False,
    )
    return CVAEArtifact(
        key=f"{seed:064x}",
        architecture=CVAEArchitecture(
            observation_size=observation_size,
            action_size=action_size,
            latent_size=latent,
            hidden_units=hidden_units,
            activation="relu",
        ),
        encoder_state={k: v.clone() for k, v in encoder.state_dict().items()},
        decoder_state={k: v.clone() for k, v in decoder.state_dict().items()},
        metadata={"steps": 0, "note": "random init (test fixture)"},
    )


def expert_reach(x: np.ndarray) -> np.ndarray:
    """A batched proportional controller for FetchReachDense (gripper → goal)."""
    achieved, desired = x[:, 10:13], x[:, 13:16]
    motion = np.clip(10.0 * (desired - achieved), -1.0, 1.0)
    return np.concatenate([motion, np.zeros((len(x), 1))], axis=1).astype(np.float32)
