"""Typed, frozen inputs of the policy stage: the PLAS hyperparameters and the evaluation protocol.

:class:`PolicyConfig` holds exactly the actor/critic hyperparameters that an HPO study searches
(Section 3.2, "because the latent space is fixed, HPO can be performed solely on the policy and
critic hyperparameters"). Its field names are the Optuna parameter names, so
``PolicyConfig(**study.best_params)`` rebuilds the best trial's policy. Defaults are d3rlpy
2.8.1's PLAS defaults (Appendix A.3: "All hyperparameters use d3rlpy default values").

:class:`CoupledCVAEConfig` describes the coupled baseline's in-loop CVAE warm-up (Section 4.3,
configuration (1)); :class:`EvaluationConfig` the evaluation protocol (Appendix A.3: 10 env
seeds × 10 episodes). All three validate on construction and raise
:class:`~autorl.errors.SpecError` whose message starts with ``<Class>.<field>``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Literal

from autorl.errors import SpecError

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
"""Activations d3rlpy's ``VectorEncoderFactory`` accepts that make sense for an MLP."""

OPTIMIZERS = ("adam", "adamw")
"""Optimiser families for actor and critic (d3rlpy ``AdamFactory`` / ``AdamWFactory``)."""


def _fail(cls: str, name: str, problem: str, value: Any) -> SpecError:
    return SpecError(f"{cls}.{name}: {problem}, got {value!r}")


def _check_number(cls: str, name: str, value: Any, *, integer: bool = False) -> float:
    """Reject bools, strings and non-finite numbers; return the value as float."""
    ok = isinstance(value, int) if integer else isinstance(value, int | float)
    if isinstance(value, bool) or not ok:
        raise _fail(cls, name, "must be an integer" if integer else "must be a number", value)
    if not math.isfinite(float(value)):
        raise _fail(cls, name, "must be finite", value)
    return float(value)


def _coerce_floats(obj: Any, names: tuple[str, ...]) -> None:
    """Store ints given for float fields as floats (Optuna and YAML may give ``1`` for ``1.0``)."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, int) and not isinstance(value, bool):
            object.__setattr__(obj, name, float(value))


def _from_dict(cls: Any, data: dict[str, Any]) -> Any:
    known = {f.name for f in fields(cls)}
    body = {k: v for k, v in data.items() if k != "schema"}
    unknown = sorted(set(body) - known)
    if unknown:
        raise SpecError(f"{cls.__name__}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return cls(**body)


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
        _coerce_floats(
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
            ),
        )
        for name in ("actor_learning_rate", "critic_learning_rate", "adam_eps"):
            if _check_number(c, name, getattr(self, name)) <= 0:
                raise _fail(c, name, "must be > 0", getattr(self, name))
        for name in (
            "batch_size",
            "n_critics",
            "actor_hidden_size",
            "actor_hidden_layers",
            "critic_hidden_size",
            "critic_hidden_layers",
        ):
            if _check_number(c, name, getattr(self, name), integer=True) < 1:
                raise _fail(c, name, "must be ≥ 1", getattr(self, name))
        if not 0 < _check_number(c, "gamma", self.gamma) <= 1:
            raise _fail(c, "gamma", "must be in (0, 1]", self.gamma)
        if not 0 < _check_number(c, "tau", self.tau) <= 1:
            raise _fail(c, "tau", "must be in (0, 1]", self.tau)
        if not 0 <= _check_number(c, "lam", self.lam) <= 1:
            raise _fail(c, "lam", "must be in [0, 1]", self.lam)
        for name in ("adam_beta1", "adam_beta2"):
            if not 0 <= _check_number(c, name, getattr(self, name)) < 1:
                raise _fail(c, name, "must be in [0, 1)", getattr(self, name))
        for name in ("actor_weight_decay", "critic_weight_decay"):
            if _check_number(c, name, getattr(self, name)) < 0:
                raise _fail(c, name, "must be ≥ 0", getattr(self, name))
        if self.activation not in ACTIVATIONS:
            raise _fail(c, "activation", f"must be one of {', '.join(ACTIVATIONS)}", self.activation)
        if self.optimizer not in OPTIMIZERS:
            raise _fail(c, "optimizer", f"must be one of {', '.join(OPTIMIZERS)}", self.optimizer)
        if not isinstance(self.critic_layer_norm, bool):
            raise _fail(c, "critic_layer_norm", "must be a bool", self.critic_layer_norm)
        if self.clip_grad_norm is not None:
            if isinstance(self.clip_grad_norm, int) and not isinstance(self.clip_grad_norm, bool):
                object.__setattr__(self, "clip_grad_norm", float(self.clip_grad_norm))
            if _check_number(c, "clip_grad_norm", self.clip_grad_norm) <= 0:
                raise _fail(c, "clip_grad_norm", "must be > 0 or None", self.clip_grad_norm)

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
        """Rebuild from :meth:`to_dict` output; unknown keys raise :class:`SpecError`."""
        result: PolicyConfig = _from_dict(cls, data)
        return result


@dataclass(frozen=True, kw_only=True)
class CoupledCVAEConfig:
    """The coupled baseline's CVAE: trained inside PLAS's own warm-up (Section 4.3, config (1)).

    Stock d3rlpy PLAS: the first ``warmup_steps`` gradient steps train only the CVAE on D_full
    (here ``warmup_fraction`` × the run's total steps, Appendix A.3: "50% of the total steps"),
    the rest train only actor and critics. Known d3rlpy 2.8.1 quirk kept on purpose (this *is*
    the stock baseline): the CVAE optimiser is built from the critic's optimiser factory, so
    it inherits :class:`PolicyConfig`'s critic optimiser settings (family, betas, eps, critic
    weight decay, grad clipping) with :attr:`learning_rate` as its learning rate. At d3rlpy
    defaults the two factories are identical, so the paper's baseline is unaffected.
    """

    warmup_fraction: float = 0.5
    """Fraction of the total steps spent on the CVAE warm-up (ignored if ``warmup_steps`` set)."""
    warmup_steps: int | None = None
    """Absolute warm-up steps, overriding ``warmup_fraction``."""
    hidden_units: tuple[int, ...] = (256, 256)
    """Hidden layers of the CVAE encoder and decoder (d3rlpy's imitator encoder factory)."""
    activation: str = "relu"
    """Activation of the CVAE encoder and decoder."""
    learning_rate: float = 1e-4
    """CVAE learning rate (d3rlpy's ``imitator_learning_rate``)."""
    beta: float = 0.5
    """KL weight of the CVAE loss (d3rlpy's ``beta``)."""

    def __post_init__(self) -> None:
        c = "CoupledCVAEConfig"
        _coerce_floats(self, ("warmup_fraction", "learning_rate", "beta"))
        object.__setattr__(self, "hidden_units", tuple(self.hidden_units))
        if not 0 <= _check_number(c, "warmup_fraction", self.warmup_fraction) < 1:
            raise _fail(c, "warmup_fraction", "must be in [0, 1)", self.warmup_fraction)
        if self.warmup_steps is not None and _check_number(c, "warmup_steps", self.warmup_steps, integer=True) < 0:
            raise _fail(c, "warmup_steps", "must be ≥ 0 or None", self.warmup_steps)
        if not self.hidden_units or any(
            isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden_units
        ):
            raise _fail(c, "hidden_units", "must be a non-empty tuple of positive ints", self.hidden_units)
        if self.activation not in ACTIVATIONS:
            raise _fail(c, "activation", f"must be one of {', '.join(ACTIVATIONS)}", self.activation)
        if _check_number(c, "learning_rate", self.learning_rate) <= 0:
            raise _fail(c, "learning_rate", "must be > 0", self.learning_rate)
        if _check_number(c, "beta", self.beta) < 0:
            raise _fail(c, "beta", "must be ≥ 0", self.beta)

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
        result: CoupledCVAEConfig = _from_dict(cls, data)
        return result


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
        for name in ("n_seeds", "n_episodes"):
            if _check_number(c, name, getattr(self, name), integer=True) < 1:
                raise _fail(c, name, "must be ≥ 1", getattr(self, name))
        if _check_number(c, "seed", self.seed, integer=True) < 0:
            raise _fail(c, "seed", "must be ≥ 0", self.seed)
        if self.vectorization not in ("auto", "sync", "async"):
            raise _fail(c, "vectorization", "must be auto, sync or async", self.vectorization)
        for name in ("n_envs", "n_workers"):
            value = getattr(self, name)
            if value is not None and _check_number(c, name, value, integer=True) < 1:
                raise _fail(c, name, "must be ≥ 1 or None", value)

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
        result: EvaluationConfig = _from_dict(cls, data)
        return result
