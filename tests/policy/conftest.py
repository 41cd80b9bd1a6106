"""Policy-stage fixtures: a small PolicyConfig and a CVAE artifact made without autorl.latent.

The artifact is what the latent stage would produce (the contract in
``autorl/latent/_artifact.py``): ``state_dict``s of d3rlpy's ``VAEEncoder``/``VAEDecoder``
built by d3rlpy's own builders with PLAS's arguments, here randomly initialised.
"""

from __future__ import annotations

import pytest

from autorl.latent._artifact import CVAEArtifact
from autorl.policy import PolicyConfig
from tests.policy.policy_helpers import make_artifact


@pytest.fixture
def artifact() -> CVAEArtifact:
    """A random-init CVAE artifact for FetchReachDense's shapes (state 16, action 4)."""
    return make_artifact()


@pytest.fixture
def small_config() -> PolicyConfig:
    return PolicyConfig(batch_size=32, actor_hidden_size=32, critic_hidden_size=32)
