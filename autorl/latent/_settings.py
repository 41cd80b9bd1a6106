"""The registry's settings: one frozen, validated config, and the one place its environment is read.

:class:`RegistrySettings` is what a :class:`~autorl.latent.CVAERegistry` runs with (leases,
polling, waiting, build attempts). :meth:`RegistrySettings.from_environment` fills every field
that is not given from ``AUTORL_CVAE_LEASE_SECONDS``, ``AUTORL_CVAE_POLL_SECONDS`` and
``AUTORL_CVAE_WAIT_TIMEOUT`` (tests and the multiprocess suite shorten leases this way), then the
defaults; nothing else in the registry reads the environment.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from autorl._validate import number
from autorl.errors import RegistryError

__all__ = ["ENVIRONMENT", "RegistrySettings"]

ENVIRONMENT = {
    "lease_seconds": "AUTORL_CVAE_LEASE_SECONDS",
    "poll_seconds": "AUTORL_CVAE_POLL_SECONDS",
    "wait_timeout": "AUTORL_CVAE_WAIT_TIMEOUT",
}
"""Field → the environment variable that sets it when the caller does not."""


@dataclass(frozen=True, kw_only=True)
class RegistrySettings:
    """How the registry's exactly-once training behaves (DESIGN.md §3, "Registry").

    Example:
        >>> RegistrySettings(lease_seconds=8).renew_every
        2.0
    """

    lease_seconds: float = 60.0
    """Lease of a build: a build whose trainer stops renewing for this long is taken over."""
    poll_seconds: float = 1.0
    """How often waiters re-read the row."""
    wait_timeout: float = 24 * 3600.0
    """Seconds a caller waits for another worker's build before giving up."""
    max_failed_builds: int = 3
    """Failed (or killed) builds of one key after which callers get an error instead of another attempt."""
    renew_seconds: float | None = None
    """Interval of lease renewals; ``None``: a quarter of the lease (at least 0.05 s)."""

    def __post_init__(self) -> None:
        for name in ("lease_seconds", "poll_seconds", "wait_timeout"):
            number("RegistrySettings", name, getattr(self, name), gt=0)
        number("RegistrySettings", "max_failed_builds", self.max_failed_builds, integer=True, ge=1)
        if self.renew_seconds is not None:
            number("RegistrySettings", "renew_seconds", self.renew_seconds, gt=0)

    @property
    def renew_every(self) -> float:
        """Seconds between lease renewals (:attr:`renew_seconds`, or a quarter of the lease)."""
        return float(self.renew_seconds) if self.renew_seconds is not None else max(0.05, self.lease_seconds / 4)

    @classmethod
    def from_environment(cls, **given: Any) -> RegistrySettings:
        """Settings from the fields ``given`` (None: not given), else :data:`ENVIRONMENT`, else the defaults.

        Raises:
            RegistryError: an environment variable is not a number of seconds > 0.
            ConfigError: a given field is out of range.
        """
        fields = {k: v for k, v in given.items() if v is not None}
        for name, var in ENVIRONMENT.items():
            raw = os.environ.get(var, "")
            if name in fields or raw == "":
                continue
            try:
                value = float(raw)
            except ValueError:
                raise RegistryError(f"{var}={raw!r}: expected a number of seconds") from None
            if not value > 0:
                raise RegistryError(f"{var}={raw!r}: must be > 0")
            fields[name] = value
        return cls(**fields)
