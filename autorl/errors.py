"""Typed errors raised by every pipeline stage.

The CLI turns any :class:`AutorlError` into one line on stderr and exit code 2; anything else
is a bug and keeps its traceback. Messages are one line and name the file or field at fault
plus, where there is one, the fix.
"""

from __future__ import annotations

__all__ = [
    "ArtifactError",
    "AutorlError",
    "DatasetError",
    "DistillError",
    "NonFiniteLossError",
    "RegistryError",
    "SpecError",
    "TrainingError",
]


class AutorlError(Exception):
    """Base class of every error a user can cause (bad input, missing file, busy registry)."""


class DatasetError(AutorlError):
    """A dataset file is missing, malformed, or inconsistent with its task."""


class DistillError(AutorlError):
    """Distillation parameters are invalid for the given dataset."""


class SpecError(AutorlError):
    """A study spec or a config field is invalid; the message starts with the field's path."""


class RegistryError(AutorlError):
    """The CVAE artifact registry cannot claim, build or load an artifact."""


class ArtifactError(RegistryError):
    """An artifact's payload is missing, corrupt (checksum mismatch) or incompatible."""


class TrainingError(AutorlError):
    """Training cannot proceed (bad configuration, incompatible artifact)."""


class NonFiniteLossError(TrainingError):
    """A loss became NaN or infinite during training."""
