"""The CVAE pre-training settings: one frozen, keyword-only, validated config.

Every field that changes the trained weights goes into the registry key (see
:func:`autorl.latent.cvae_key`); ``device`` does not (CPU and GPU runs of one config are the
same experiment, though not bit-identical).

Defaults are d3rlpy's PLAS imitator defaults (``imitator_learning_rate=1e-4``, Adam,
``beta=0.5``, ``batch_size=100``, ``VectorEncoderFactory([256, 256], "relu")``) and the
paper's middle adaptive setting (δ = 6 %, W = 10k, P = 2; Appendix A.3).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from autorl._fs import canonical_json
from autorl._validate import choice, from_dict, number, positive_ints, store_floats
from autorl.errors import ConfigError

__all__ = [
    "ACTIVATIONS",
    "CONFIG_SCHEMA_VERSION",
    "DEFAULT_MAX_STEPS",
    "OPTIMIZER_KWARGS",
    "CVAEConfig",
    "CVAENetworkConfig",
]

CONFIG_SCHEMA_VERSION = 1
"""Version of :meth:`CVAEConfig.to_dict`'s layout."""

DEFAULT_MAX_STEPS = 1_000_000
"""Hard cap of an adaptive run when ``max_steps`` is not given (the paper's total steps)."""

ACTIVATIONS = ("relu", "gelu", "tanh", "swish", "none", "geglu")
"""Activation names ``d3rlpy.models.utility.create_activation`` accepts."""

OPTIMIZER_KWARGS: dict[str, frozenset[str]] = {
    # d3rlpy optimizer factory type -> the factory's dataclass fields we pass through
    # (``lr_scheduler_factory`` is left out: schedules are not part of the paper's protocol).
    "adam": frozenset({"betas", "eps", "weight_decay", "amsgrad", "clip_grad_norm"}),
    "adam_w": frozenset({"betas", "eps", "weight_decay", "amsgrad", "clip_grad_norm"}),
    "sgd": frozenset({"momentum", "dampening", "weight_decay", "nesterov", "clip_grad_norm"}),
    "rmsprop": frozenset({"alpha", "eps", "weight_decay", "momentum", "centered", "clip_grad_norm"}),
}
"""Optimiser names (d3rlpy ``OptimizerFactory.get_type()``) and the keyword arguments each takes."""

Mode = Literal["adaptive", "fixed"]


@dataclass(frozen=True, kw_only=True)
class CVAENetworkConfig:
    """The CVAE's network and loss: what the decoupled artifact and the coupled baseline share.

    :class:`CVAEConfig` (the registry's pre-training) and
    :class:`~autorl.policy.CoupledCVAEConfig` (stock PLAS's in-loop warm-up) both extend it, so
    the two can be given the same network with the same fields and one validation.
    """

    learning_rate: float = 1e-4
    """Imitator learning rate (d3rlpy ``imitator_learning_rate``)."""
    beta: float = 0.5
    """Weight of the KL term in the optimised loss (d3rlpy PLAS ``beta``)."""
    hidden_units: tuple[int, ...] = (256, 256)
    """Hidden layers of the imitator ``VectorEncoderFactory``."""
    activation: str = "relu"
    """Activation of the imitator ``VectorEncoderFactory``."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        store_floats(self, ("learning_rate", "beta"))
        number(c, "learning_rate", self.learning_rate, gt=0)
        number(c, "beta", self.beta, ge=0)
        object.__setattr__(self, "hidden_units", positive_ints(c, "hidden_units", self.hidden_units))
        choice(c, "activation", self.activation, ACTIVATIONS)


@dataclass(frozen=True, kw_only=True)
class CVAEConfig(CVAENetworkConfig):
    """How to pre-train one CVAE (Algorithm 2, lines 1–14).

    Either adaptive (stop on a reconstruction-loss plateau, capped at ``max_steps``) or fixed
    (exactly ``fixed_steps`` updates, the paper's "Decoupled (Fixed)" configuration). In fixed
    mode the plateau checks are still computed and recorded, but never stop training, and
    δ/W/P do not enter the registry key.

    Example:
        >>> cfg = CVAEConfig(delta=0.03, window=5_000, patience=2, seed=1)
        >>> cfg.mode, cfg.step_limit
        ('adaptive', 1000000)
        >>> CVAEConfig(fixed_steps=250_000).mode
        'fixed'
    """

    optimizer: str = "adam"
    """d3rlpy optimizer factory type: ``adam``, ``adam_w``, ``sgd`` or ``rmsprop``."""
    optimizer_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments of that factory (e.g. ``{"weight_decay": 1e-4}``); JSON values only."""
    batch_size: int = 100
    """Transitions per update, sampled uniformly with replacement (d3rlpy PLAS ``batch_size``)."""
    delta: float = 0.06
    """Plateau threshold δ on the relative improvement Δ (Equation 8)."""
    window: int = 10_000
    """Window size W in updates (Algorithm 2, line 5)."""
    patience: int = 2
    """Patience P: consecutive checks with Δ < δ that stop training (line 10)."""
    max_steps: int | None = None
    """Hard cap of an adaptive run (stop reason ``max_steps``); None means 1,000,000."""
    fixed_steps: int | None = None
    """Train exactly this many updates instead (stop reason ``fixed``); excludes ``max_steps``."""
    seed: int = 0
    """Seeds weight initialisation, reparameterisation noise and batch sampling."""
    device: str = "cpu"
    """Torch device; not part of the key. Runs are bit-for-bit reproducible on CPU only."""

    def __post_init__(self) -> None:
        super().__post_init__()
        c = "CVAEConfig"
        object.__setattr__(self, "optimizer_kwargs", dict(self.optimizer_kwargs))
        store_floats(self, ("delta",))
        choice(c, "optimizer", self.optimizer, OPTIMIZER_KWARGS)
        allowed = OPTIMIZER_KWARGS[self.optimizer]
        unknown = sorted(set(self.optimizer_kwargs) - allowed)
        if unknown:
            raise ConfigError(
                c,
                "optimizer_kwargs",
                f"has unknown key(s) for {self.optimizer}; allowed: {', '.join(sorted(allowed))}",
                unknown,
            )
        try:
            canonical_json(self.optimizer_kwargs)
        except (TypeError, ValueError):
            raise ConfigError(
                c, "optimizer_kwargs", "values must be finite JSON values", self.optimizer_kwargs
            ) from None
        number(c, "batch_size", self.batch_size, integer=True, ge=1)
        number(c, "delta", self.delta, ge=0, lt=1)
        number(c, "window", self.window, integer=True, ge=1)
        number(c, "patience", self.patience, integer=True, ge=1)
        if self.max_steps is not None:
            number(c, "max_steps", self.max_steps, integer=True, ge=1)
        if self.fixed_steps is not None:
            number(c, "fixed_steps", self.fixed_steps, integer=True, ge=1)
            if self.max_steps is not None:
                raise ConfigError(
                    c,
                    "fixed_steps",
                    "must be None when max_steps is set (fixed mode trains exactly fixed_steps updates; "
                    "adaptive mode stops on a plateau or at max_steps)",
                    self.fixed_steps,
                )
        number(c, "seed", self.seed, integer=True, ge=0)
        if not isinstance(self.device, str) or not self.device:
            raise ConfigError(c, "device", "must be a torch device string such as 'cpu' or 'cuda:0'", self.device)

    def __hash__(self) -> int:
        return hash(canonical_json(self.to_dict()))

    # -- derived ---------------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        """``fixed`` when ``fixed_steps`` is set, else ``adaptive``."""
        return "fixed" if self.fixed_steps is not None else "adaptive"

    @property
    def step_limit(self) -> int:
        """The most updates this config can train: ``fixed_steps`` or the ``max_steps`` cap."""
        if self.fixed_steps is not None:
            return self.fixed_steps
        return self.max_steps if self.max_steps is not None else DEFAULT_MAX_STEPS

    def key_fields(self) -> dict[str, Any]:
        """The fields that change the weights, as they enter the registry key.

        In fixed mode the plateau settings cannot change the weights and are left out, so
        fixed runs that differ only in δ/W/P share one artifact.
        """
        d = self.to_dict()
        d.pop("schema")
        d.pop("device")
        if self.mode == "fixed":
            for name in ("delta", "window", "patience", "max_steps"):
                d.pop(name)
        else:
            d.pop("fixed_steps")
            d["max_steps"] = self.step_limit
        d["mode"] = self.mode
        return d

    # -- serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict with a ``schema`` version (never pickle)."""
        return {
            "schema": CONFIG_SCHEMA_VERSION,
            "learning_rate": float(self.learning_rate),
            "optimizer": self.optimizer,
            "optimizer_kwargs": dict(self.optimizer_kwargs),
            "beta": float(self.beta),
            "batch_size": self.batch_size,
            "hidden_units": list(self.hidden_units),
            "activation": self.activation,
            "delta": float(self.delta),
            "window": self.window,
            "patience": self.patience,
            "max_steps": self.max_steps,
            "fixed_steps": self.fixed_steps,
            "seed": self.seed,
            "device": self.device,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CVAEConfig:
        """Inverse of :meth:`to_dict`; rejects unknown keys and other schema versions."""
        data = dict(data)
        if isinstance(data.get("hidden_units"), list):
            data["hidden_units"] = tuple(data["hidden_units"])
        return from_dict(cls, data, schema=CONFIG_SCHEMA_VERSION)
