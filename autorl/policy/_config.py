"""Typed, frozen inputs of the policy stage: the PLAS hyperparameters and the evaluation protocol.

:class:`PolicyConfig` holds exactly the actor/critic hyperparameters that an HPO study searches
(Section 3.2, "because the latent space is fixed, HPO can be performed solely on the policy and
critic hyperparameters"). Its field names are the Optuna parameter names, so
``PolicyConfig(**study.best_params)`` rebuilds the best trial's policy. Defaults are d3rlpy
2.8.1's PLAS defaults (Appendix A.3: "All hyperparameters use d3rlpy default values").

:class:`CoupledCVAEConfig` describes the coupled baseline's in-loop CVAE warm-up (Section 4.3,
configuration (1)); :class:`EvaluationConfig` the evaluation protocol (Appendix A.3: 10 env
seeds × 10 episodes). All three validate on construction and raise
:class:`~autorl.errors.ConfigError` (``<Class>.<field>: must be …, got …``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal

from autorl._validate import choice, flag, from_dict, number, optional_number, store_floats
from autorl.latent._config import CVAENetworkConfig

__all__ = [
    "ACTIVATIONS",
    "CONFIG_SCHEMA_VERSION",
    "OPTIMIZERS",
    "CoupledCVAEConfig",
    "EvaluationConfig",
    "PolicyConfig",
]

CONFIG_SCHEMA_VERSION = 1
"""Version of the ``to_dict`` layout of the configs in this module."""

ACTIVATIONS = ("relu", "tanh", "swish", "gelu")
"""Actor/critic activations (d3rlpy ``VectorEncoderFactory`` names that make sense for an MLP)."""

OPTIMIZERS = ("adam", "adamw")
"""Optimiser families for actor and critic (d3rlpy ``AdamFactory`` / ``AdamWFactory``)."""


@dataclass(frozen=True, kw_only=True)
class PolicyConfig:
    """Actor/critic hyperparameters of PLAS (Algorithm 2, lines 15–22); the HPO search space.

    Every field maps onto ``d3rlpy.algos.PLASConfig`` in exactly one place,
    :func:`autorl.policy.to_plas_config`. The CVAE is *not* configured here: in the decoupled
    scheme it comes frozen from an artifact, in the coupled baseline from
    :class:`CoupledCVAEConfig`.

    Example:
        >>> from autorl.policy import PolicyConfig
        >>> PolicyConfig(actor_learning_rate=3e-4, n_critics=4).n_critics
        4
        >>> PolicyConfig(**{"gamma": 0.95, "lam": 1.0}).gamma  # e.g. study.best_params
        0.95
    """

    actor_learning_rate: float = 1e-4
    """Learning rate of the latent policy π_φ (Algorithm 2, line 21)."""
    critic_learning_rate: float = 1e-3
    """Learning rate of the critics Q_θ (Algorithm 2, line 20)."""
    batch_size: int = 100
    """Transitions per gradient step, sampled uniformly from D_full (Algorithm 2, line 17)."""
    gamma: float = 0.99
    """Discount factor of the TD target."""
    tau: float = 0.005
    """Polyak coefficient of the target actor and critics."""
    n_critics: int = 2
    """Size of the critic ensemble."""
    lam: float = 0.75
    """λ: weight of the ensemble minimum vs maximum in the target (BCQ-style soft clipped double Q)."""
    actor_hidden_size: int = 256
    """Width of each hidden layer of the actor."""
    actor_hidden_layers: int = 2
    """Number of hidden layers of the actor."""
    critic_hidden_size: int = 256
    """Width of each hidden layer of each critic."""
    critic_hidden_layers: int = 2
    """Number of hidden layers of each critic."""
    activation: Literal["relu", "tanh", "swish", "gelu"] = "relu"
    """Hidden activation of actor and critics (the CVAE's is fixed by its artifact)."""
    critic_layer_norm: bool = False
    """Insert LayerNorm after each hidden layer of the critics."""
    optimizer: Literal["adam", "adamw"] = "adam"
    """Optimiser family of actor and critics (``adamw`` decouples weight decay)."""
    adam_beta1: float = 0.9
    """First-moment decay of the actor and critic optimisers."""
    adam_beta2: float = 0.999
    """Second-moment decay of the actor and critic optimisers."""
    adam_eps: float = 1e-8
    """Denominator epsilon of the actor and critic optimisers."""
    actor_weight_decay: float = 0.0
    """Weight decay of the actor's optimiser."""
    critic_weight_decay: float = 0.0
    """Weight decay of the critics' optimiser."""
    clip_grad_norm: float | None = None
    """Clip actor and critic gradients to this global norm (``None``: no clipping)."""

    def __post_init__(self) -> None:
        c = "PolicyConfig"
        store_floats(
            self,
            (
                "actor_learning_rate",
                "critic_learning_rate",
                "gamma",
                "tau",
                "lam",
                "adam_beta1",
                "adam_beta2",
                "adam_eps",
                "actor_weight_decay",
                "critic_weight_decay",
                "clip_grad_norm",
            ),
        )
        for name in ("actor_learning_rate", "critic_learning_rate", "adam_eps"):
            number(c, name, getattr(self, name), gt=0)
        for name in (
            "batch_size",
            "n_critics",
            "actor_hidden_size",
            "actor_hidden_layers",
            "critic_hidden_size",
            "critic_hidden_layers",
        ):
            number(c, name, getattr(self, name), integer=True, ge=1)
        number(c, "gamma", self.gamma, gt=0, le=1)
        number(c, "tau", self.tau, gt=0, le=1)
        number(c, "lam", self.lam, ge=0, le=1)
        for name in ("adam_beta1", "adam_beta2"):
            number(c, name, getattr(self, name), ge=0, lt=1)
        for name in ("actor_weight_decay", "critic_weight_decay"):
            number(c, name, getattr(self, name), ge=0)
        choice(c, "activation", self.activation, ACTIVATIONS)
        choice(c, "optimizer", self.optimizer, OPTIMIZERS)
        flag(c, "critic_layer_norm", self.critic_layer_norm)
        optional_number(c, "clip_grad_norm", self.clip_grad_norm, gt=0)

    @property
    def actor_hidden_units(self) -> tuple[int, ...]:
        """The actor's hidden layers as d3rlpy's ``hidden_units``."""
        return (self.actor_hidden_size,) * self.actor_hidden_layers

    @property
    def critic_hidden_units(self) -> tuple[int, ...]:
        """The critics' hidden layers as d3rlpy's ``hidden_units``."""
        return (self.critic_hidden_size,) * self.critic_hidden_layers

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict with a schema version (the inverse of :meth:`from_dict`)."""
        return {"schema": CONFIG_SCHEMA_VERSION, **{f.name: getattr(self, f.name) for f in fields(self)}}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Rebuild from :meth:`to_dict` output; unknown keys raise :class:`~autorl.errors.ConfigError`."""
        return from_dict(cls, data, schema=CONFIG_SCHEMA_VERSION)


@dataclass(frozen=True, kw_only=True)
class CoupledCVAEConfig(CVAENetworkConfig):
    """The coupled baseline's CVAE: trained inside PLAS's own warm-up (Section 4.3, config (1)).

    Stock d3rlpy PLAS: the first ``warmup_steps`` gradient steps train only the CVAE on D_full
    (here ``warmup_fraction`` × the run's total steps, Appendix A.3: "50% of the total steps"),
    the rest train only actor and critics. The network fields (``learning_rate``, ``beta``,
    ``hidden_units``, ``activation``) are :class:`~autorl.latent.CVAENetworkConfig`'s, the same
    ones a decoupled :class:`~autorl.latent.CVAEConfig` has. Known d3rlpy 2.8.1 quirk kept on
    purpose (this *is* the stock baseline): the CVAE optimiser is built from the critic's
    optimiser factory, so it inherits :class:`PolicyConfig`'s critic optimiser settings (family,
    betas, eps, critic weight decay, grad clipping) with :attr:`learning_rate` as its learning
    rate. At d3rlpy defaults the two factories are identical, so the paper's baseline is unaffected.
    """

    warmup_fraction: float = 0.5
    """Fraction of the total steps spent on the CVAE warm-up (ignored if ``warmup_steps`` set)."""
    warmup_steps: int | None = None
    """Absolute warm-up steps, overriding ``warmup_fraction``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        c = "CoupledCVAEConfig"
        store_floats(self, ("warmup_fraction",))
        number(c, "warmup_fraction", self.warmup_fraction, ge=0, lt=1)
        optional_number(c, "warmup_steps", self.warmup_steps, integer=True, ge=0)

    def resolve_warmup(self, total_steps: int) -> int:
        """Warm-up steps for a run of ``total_steps`` gradient steps."""
        if self.warmup_steps is not None:
            return min(self.warmup_steps, total_steps)
        return round(self.warmup_fraction * total_steps)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["hidden_units"] = list(self.hidden_units)
        return {"schema": CONFIG_SCHEMA_VERSION, **d}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CoupledCVAEConfig:
        data = dict(data)
        if "hidden_units" in data:
            data["hidden_units"] = tuple(data["hidden_units"])
        return from_dict(cls, data, schema=CONFIG_SCHEMA_VERSION)


@dataclass(frozen=True, kw_only=True)
class EvaluationConfig:
    """The evaluation protocol (Appendix A.3): ``n_seeds`` env seeds × ``n_episodes`` episodes.

    Episode ``j`` of env seed ``s`` resets its env with a seed drawn from
    ``SeedSequence([s, j, EVAL_SEED_TAG])``, so each episode is a pure function of ``(s, j)``
    and of the policy, whatever the vectorisation; the tag keeps evaluation starts apart from
    the data collection's (which uses ``SeedSequence([seed, j])``).
    """

    n_seeds: int = 10
    """Number of environment seeds (the paper's 10)."""
    n_episodes: int = 10
    """Episodes per seed (the paper's 10)."""
    seed: int = 0
    """First env seed; the seeds are ``seed, seed + 1, …, seed + n_seeds - 1``."""
    vectorization: Literal["auto", "sync", "async"] = "auto"
    """``async``: an ``AsyncVectorEnv`` of ``n_workers`` worker processes; ``sync``: one
    ``SyncVectorEnv`` in this process; ``auto``: ``async`` when more than one core is usable."""
    n_envs: int | None = None
    """Fetch envs stepping at once, i.e. rows of each batched policy call (``None``: see
    :func:`autorl.policy.default_n_envs`); rounded up to a multiple of ``n_workers``."""
    n_workers: int | None = None
    """Worker processes of the async vector env (``None``: one per usable core)."""

    def __post_init__(self) -> None:
        c = "EvaluationConfig"
        number(c, "n_seeds", self.n_seeds, integer=True, ge=1)
        number(c, "n_episodes", self.n_episodes, integer=True, ge=1)
        number(c, "seed", self.seed, integer=True, ge=0)
        choice(c, "vectorization", self.vectorization, ("auto", "sync", "async"))
        optional_number(c, "n_envs", self.n_envs, integer=True, ge=1)
        optional_number(c, "n_workers", self.n_workers, integer=True, ge=1)

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(range(self.seed, self.seed + self.n_seeds))

    @property
    def n_total(self) -> int:
        """Episodes per evaluation."""
        return self.n_seeds * self.n_episodes

    def to_dict(self) -> dict[str, Any]:
        return {"schema": CONFIG_SCHEMA_VERSION, **{f.name: getattr(self, f.name) for f in fields(self)}}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvaluationConfig:
        return from_dict(cls, data, schema=CONFIG_SCHEMA_VERSION)
