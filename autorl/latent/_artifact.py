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

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import torch

__all__ = ["CVAEArchitecture", "CVAEArtifact", "LossCurve", "loss_curve_from_history"]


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


@dataclass(frozen=True, kw_only=True)
class LossCurve:
    """A CVAE's reconstruction-loss curve: block means of consecutive updates and their steps.

    Point ``i`` is the mean loss of block ``i`` (updates ``i·every + 1 … (i + 1)·every``, the
    last block possibly shorter) and is placed at that block's **last** update, ``steps[i] =
    min((i + 1)·every, last_step)`` (1-based gradient steps). Why the end and not the centre:

    * a point at step ``b`` uses only updates that have happened by ``b``, the convention of
      the plateau rule itself (μ at check ``t`` is the mean of the ``W`` updates ending at
      ``t``, recorded "at step ``t``"), so curves, plateau checks and stop steps share one axis;
    * the last point lands exactly on the step the training stopped at (the stop mark sits
      on the curve's end) and, with ``every == 1``, each point is at its own step;
    * steps stay integers (a centre is a half-integer for even blocks).

    The cost is a lag of ``(every − 1) / 2`` steps on a falling curve: at most 400 points over
    a run that is invisible on the plot.

    Built by :func:`loss_curve_from_history` (or :meth:`CVAEArtifact.loss_curve`);
    :meth:`to_dict` / :meth:`from_dict` read and write the run files' ``{"every", "recon"}``.
    """

    every: int
    """Updates per point (the block size; the last block may hold fewer)."""
    steps: tuple[int, ...]
    """Gradient step of each point: the last update of its block."""
    recon: tuple[float, ...]
    """Mean reconstruction loss of each block."""
    kl: tuple[float, ...] | None = None
    """Mean KL term of each block, when the history has it."""

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        if len(self.steps) != len(self.recon):
            raise ValueError(f"{len(self.steps)} steps for {len(self.recon)} reconstruction losses")
        if self.kl is not None and len(self.kl) != len(self.recon):
            raise ValueError(f"{len(self.kl)} KL values for {len(self.recon)} reconstruction losses")

    def __len__(self) -> int:
        return len(self.recon)

    @property
    def last_step(self) -> int:
        """Step of the last point (0 when the curve is empty)."""
        return self.steps[-1] if self.steps else 0

    def to_dict(self, *, kl: bool = False) -> dict[str, Any]:
        """``{"every": n, "recon": [...]}`` (plus ``"kl"`` with ``kl=True`` when there is one).

        The steps are not written: :meth:`from_dict` derives them from ``every`` and the run's
        step count.
        """
        d: dict[str, Any] = {"every": self.every, "recon": list(self.recon)}
        if kl and self.kl is not None:
            d["kl"] = list(self.kl)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, last_step: int | None = None) -> LossCurve:
        """Read :meth:`to_dict`'s layout (the same as ``metadata["loss_history"]``) back.

        Args:
            data: ``{"every": n, "recon": [...], "kl": [...]?}``.
            last_step: Updates the CVAE trained (places the last, possibly partial, block);
                None: every block is full.
        """
        return loss_curve_from_history(data, last_step=last_step)


def _group_means(values: Sequence[float], group: int) -> list[float]:
    return [float(np.mean(values[i : i + group])) for i in range(0, len(values), group)]


def loss_curve_from_history(
    history: Mapping[str, Any], *, last_step: int | None = None, max_points: int | None = None
) -> LossCurve:
    """The :class:`LossCurve` of a stored loss history, at most ``max_points`` points.

    Args:
        history: ``{"every": n, "recon": [...], "kl": [...]?}``, block means of ``n`` updates
            each: an artifact's ``metadata["loss_history"]`` or a reproduction run file's
            ``loss_curve``.
        last_step: Updates trained (an artifact's ``steps``): the last point goes there, so a
            partial last block is placed at its own last update. None: ``every · len(recon)``
            of ``history`` (all its blocks full). A value beyond that (a history that stops
            short of the training) leaves every block full.
        max_points: Downsample to at most this many points: when there are more, ``g =
            ceil(len / max_points)`` consecutive points become one (their unweighted mean, so
            a partial last block counts as a full one) and ``every`` becomes ``g · every``.
            None keeps every point.

    Raises:
        ValueError: ``max_points < 1``; ``kl`` and ``recon`` differ in length; ``last_step``
            falls before the last block.

    Example:
        >>> c = loss_curve_from_history({"every": 10, "recon": [4.0, 2.0, 1.0]}, last_step=25, max_points=2)
        >>> c.every, c.steps, c.recon
        (20, (20, 25), (3.0, 1.0))
    """
    if max_points is not None and max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    every = int(history.get("every", 1)) or 1
    recon = [float(v) for v in history.get("recon", [])]
    raw_kl = history.get("kl")
    kl = None if raw_kl is None else [float(v) for v in raw_kl]
    if kl is not None and len(kl) != len(recon):
        raise ValueError(f"loss history has {len(kl)} KL values for {len(recon)} reconstruction losses")
    n = len(recon)
    end = every * n if last_step is None else int(last_step)
    if n and end <= every * (n - 1):
        raise ValueError(f"last_step {end} falls before the last block ({every * (n - 1) + 1}…{every * n})")
    if max_points is not None and n > max_points:
        group = math.ceil(n / max_points)
        recon = _group_means(recon, group)
        kl = None if kl is None else _group_means(kl, group)
        every *= group
        n = len(recon)
    return LossCurve(
        every=every,
        steps=tuple(min(every * (i + 1), end) for i in range(n)),
        recon=tuple(recon),
        kl=None if kl is None else tuple(kl),
    )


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

    def loss_curve(self, max_points: int | None = None) -> LossCurve:
        """The reconstruction- (and KL-) loss curve of ``metadata["loss_history"]``.

        Points are block means placed at their block's last step (see :class:`LossCurve`),
        downsampled to at most ``max_points`` (None: all stored points, at most 2,000).
        """
        steps = self.metadata.get("steps")
        return loss_curve_from_history(
            self.metadata.get("loss_history") or {}, last_step=int(steps) if steps else None, max_points=max_points
        )
