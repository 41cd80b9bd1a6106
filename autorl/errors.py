"""Typed errors raised by every pipeline stage.

The CLI turns any :class:`AutorlError` into one line on stderr and exit code 2; anything else
is a bug and keeps its traceback. Messages are one line and name the file or field at fault
plus, where there is one, the fix.
"""

from __future__ import annotations

__all__ = [
    "ArtifactError",
    "AutorlError",
    "ConfigError",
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


class ConfigError(SpecError):
    """A field of a frozen config is invalid (raised by :mod:`autorl._validate` for every config).

    The message is always ``Owner.field: problem, got value``; the parts are attributes too, so
    a spec can report the problem under its own key path (:meth:`at`) without parsing the text.
    """

    def __init__(self, owner: str, field: str, problem: str, value: object = ...) -> None:
        self.owner = owner
        self.field = field
        self.problem = problem
        self.value = value
        super().__init__(self.at(f"{owner}.{field}"))

    @property
    def detail(self) -> str:
        """The message without its ``Owner.field: `` prefix (``must be …, got …``)."""
        return self.problem if self.value is ... else f"{self.problem}, got {self.value!r}"

    def at(self, path: str) -> str:
        """The message with ``path`` in place of ``Owner.field`` (e.g. ``distill.k``)."""
        return f"{path}: {self.detail}"

    def __reduce__(self) -> tuple[object, ...]:  # picklable across worker processes
        return (type(self), (self.owner, self.field, self.problem, self.value))


class RegistryError(AutorlError):
    """The CVAE artifact registry cannot claim, build or load an artifact."""


class ArtifactError(RegistryError):
    """An artifact's payload is missing, corrupt (checksum mismatch) or incompatible."""


class TrainingError(AutorlError):
    """Training cannot proceed (bad configuration, incompatible artifact)."""


class NonFiniteLossError(TrainingError):
    """A loss became NaN or infinite during training."""
