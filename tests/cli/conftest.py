"""Fixtures of the CLI tests that the stage folders' conftests would otherwise give."""

from __future__ import annotations

import pytest

from autorl.latent._artifact import CVAEArtifact
from tests.policy.policy_helpers import make_artifact


@pytest.fixture
def artifact() -> CVAEArtifact:
    """A random-init CVAE artifact for FetchReachDense's shapes (as ``tests/policy/conftest.py``'s)."""
    return make_artifact()
