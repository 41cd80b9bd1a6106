"""Stage 1 of Algorithm 2: adaptive CVAE pre-training and the CVAE artifact registry.

* :class:`PlateauDetector` — the stopping rule (pure Python, DESIGN.md §3 "Plateau rule");
* :class:`CVAEConfig` and :func:`fit_cvae` — d3rlpy's own VAE trained with its own imitator
  optimiser, stopped on a reconstruction-loss plateau, at ``max_steps``, or after
  ``fixed_steps``;
* :class:`CVAEArtifact` — the frozen weights + training record the policy stage loads;
  :class:`LossCurve` / :func:`loss_curve_from_history` — its loss curve, as the reports draw it;
* :class:`CVAERegistry` and :func:`cvae_key` — content-addressed, exactly-once training
  shared by every trial, process and machine on one database.

Only :mod:`autorl.latent._d3rlpy` touches d3rlpy's torch internals.
"""

from __future__ import annotations

from autorl.latent._artifact import CVAEArchitecture, CVAEArtifact, LossCurve, loss_curve_from_history
from autorl.latent._config import DEFAULT_MAX_STEPS, CVAEConfig, CVAENetworkConfig
from autorl.latent._key import KEY_SCHEMA_VERSION, cvae_key, key_document, validate_key
from autorl.latent._plateau import PlateauCheck, PlateauDetector, replay_plateau
from autorl.latent._registry import (
    REGISTRY_STUDY,
    TRIAL_ATTR_CVAE_KEY,
    CVAERegistry,
    GCReport,
    RegistryEntry,
    RegistryResult,
    RegistryUse,
    open_registry,
)
from autorl.latent._store import InMemoryArtifactStore, resolve_artifact_store
from autorl.latent._train import fit_cvae

__all__ = [
    "DEFAULT_MAX_STEPS",
    "KEY_SCHEMA_VERSION",
    "REGISTRY_STUDY",
    "TRIAL_ATTR_CVAE_KEY",
    "CVAEArchitecture",
    "CVAEArtifact",
    "CVAEConfig",
    "CVAENetworkConfig",
    "CVAERegistry",
    "GCReport",
    "InMemoryArtifactStore",
    "LossCurve",
    "PlateauCheck",
    "PlateauDetector",
    "RegistryEntry",
    "RegistryResult",
    "RegistryUse",
    "cvae_key",
    "fit_cvae",
    "key_document",
    "loss_curve_from_history",
    "open_registry",
    "replay_plateau",
    "resolve_artifact_store",
    "validate_key",
]
