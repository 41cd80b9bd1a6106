"""What one run is: a frozen :class:`RunSpec` built from the stage configs, and its dataset.

A run is Algorithm 2 end to end for one configuration: D_full (a :class:`DatasetRef`, collected
first when the file is missing), the distilled subset D′ (a :class:`~autorl.distill.DistillConfig`,
or ``None`` to train the CVAE on D_full), the latent space (a :class:`~autorl.latent.CVAEConfig`
from the registry, or the coupled baseline's :class:`~autorl.policy.CoupledCVAEConfig`), the
actor/critic (:class:`~autorl.policy.PolicyConfig`) and the evaluation protocol. Every field is
one of the stages' own frozen configs; nothing here re-describes them. A study turns a trial's
suggestions into a ``RunSpec``; the reproduction is a fixed grid of them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from autorl._validate import choice, number, optional_number
from autorl.data import DataSource, DDPGHERConfig, HoldoutSplit
from autorl.distill import DistillConfig
from autorl.errors import ConfigError
from autorl.latent import CVAEConfig
from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig

__all__ = ["CollectConfig", "DatasetRef", "RunSpec"]


@dataclass(frozen=True, kw_only=True)
class CollectConfig:
    """How to generate D_full when its file does not exist yet (``autorl collect``'s settings)."""

    behaviour: Literal["scripted", "ddpg-her", "sac"] = "scripted"
    """``scripted`` controllers (fast, not the paper's) or DDPG+HER expert/medium-expert (Section 4.2);
    ``sac``: an SB3 SAC agent's medium and last checkpoints (non-Fetch tasks, :mod:`autorl.data._sac`)."""
    episodes: int = 300
    """Episodes to collect, half expert and half medium-expert."""
    seed: int = 0
    """Episode ``j`` is a pure function of ``(seed, j)``: every machine collects the same file."""
    workers: int | None = None
    """Rollout processes (``None``: the caller's default)."""
    timesteps: int | None = None
    """``ddpg-her``: cap on the behaviour agents' training timesteps; ``sac``: its total timesteps."""
    agents: str | None = None
    """``ddpg-her``/``sac``: the behaviour agents' directory, trained there unless it holds them
    already (e.g. a committed copy, ``autorl trim-agents``); ``None``: ``<dataset stem>-agents``
    beside the dataset file. Relative paths resolve against the current directory."""
    ddpg_her: DDPGHERConfig | None = None
    """``ddpg-her``: training settings that differ from the paper's (a mapping of
    :class:`~autorl.data.DDPGHERConfig` fields, e.g. ``{train_reward: sparse, gamma: 0.95}``);
    ``None``: the paper's settings."""

    def __post_init__(self) -> None:
        c = "CollectConfig"
        choice(c, "behaviour", self.behaviour, ("scripted", "ddpg-her", "sac"))
        number(c, "episodes", self.episodes, integer=True, ge=1)
        number(c, "seed", self.seed, integer=True, ge=0)
        optional_number(c, "workers", self.workers, integer=True, ge=1)
        optional_number(c, "timesteps", self.timesteps, integer=True, ge=1)
        if self.agents is not None:
            if not isinstance(self.agents, str) or not self.agents:
                raise ConfigError(c, "agents", "must be a directory path, or null", self.agents)
            if self.behaviour == "scripted":
                raise ConfigError(c, "agents", "only applies to behaviour ddpg-her or sac, not scripted")
        if isinstance(self.ddpg_her, Mapping):
            try:
                object.__setattr__(self, "ddpg_her", DDPGHERConfig.from_dict(self.ddpg_her))
            except ConfigError as exc:
                raise ConfigError(c, f"ddpg_her.{exc.field}", exc.problem, exc.value) from None
        if self.ddpg_her is not None:
            if not isinstance(self.ddpg_her, DDPGHERConfig):
                raise ConfigError(c, "ddpg_her", "must be a mapping of DDPG+HER settings, or null", self.ddpg_her)
            if self.behaviour != "ddpg-her":
                raise ConfigError(c, "ddpg_her", f"only applies to behaviour ddpg-her, not {self.behaviour}")

    @property
    def ddpg_her_config(self) -> DDPGHERConfig:
        """The DDPG+HER settings to train with (``timesteps``, when set, caps them)."""
        cfg = self.ddpg_her or DDPGHERConfig()
        return cfg if self.timesteps is None else replace(cfg, total_timesteps=self.timesteps)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        # only where set, so records made before the field existed describe the same collection
        if self.agents is None:
            del d["agents"]
        if self.ddpg_her is None:
            del d["ddpg_her"]
        else:
            d["ddpg_her"] = self.ddpg_her.to_dict()
        return d


@dataclass(frozen=True, kw_only=True)
class DatasetRef:
    """D_full: an HDF5 file, collected (``collect``) or imported (``source``) there first when missing."""

    path: str
    """The dataset file (for an imported source: where its conversion is cached)."""
    task: str
    """Short task name (what ``collect`` collects, and what the evaluation runs)."""
    collect: CollectConfig | None = None
    """How to create the file if it is missing (``None``: it must exist, or come from ``source``)."""
    source: DataSource | None = None
    """A local Minari dataset or a d3rlpy file, converted once into ``path``."""
    holdout: HoldoutSplit | None = None
    """Episodes kept out of training for off-policy evaluation (``None``: train on all of D_full)."""
    fingerprint: str | None = None
    """The sha256 the file must have (:meth:`~autorl.data.OfflineDataset.fingerprint`, e.g. a dataset
    committed beside its spec); ``None``: any. Checked when the file is loaded, collected or imported."""

    def __post_init__(self) -> None:
        c = "DatasetRef"
        fp = self.fingerprint
        if fp is not None and not (
            isinstance(fp, str) and len(fp) == 64 and all(ch in "0123456789abcdef" for ch in fp)
        ):
            raise ConfigError(c, "fingerprint", "must be a sha256 hex digest (64 lowercase hex digits)", fp)
        if not isinstance(self.path, str) or not self.path:
            raise ConfigError(c, "path", "must be a non-empty path", self.path)
        if not isinstance(self.task, str) or not self.task:
            raise ConfigError(c, "task", "must be a task name such as FetchReachDense", self.task)
        if self.collect is not None and not isinstance(self.collect, CollectConfig):
            raise ConfigError(c, "collect", "must be a CollectConfig or None", self.collect)
        if self.collect is not None and self.source is not None:
            raise ConfigError(c, "source", "a dataset is either collected or imported; give collect or source")


@dataclass(frozen=True, kw_only=True)
class RunSpec:
    """One run of Algorithm 2: D′ → CVAE → PLAS on D_full → evaluations (plain, picklable data).

    Example:
        >>> from autorl.latent import CVAEConfig
        >>> spec = RunSpec(dataset=DatasetRef(path="reach.h5", task="FetchReachDense"),
        ...                distill=DistillConfig(alpha=0.5, k=200), cvae=CVAEConfig(fixed_steps=500),
        ...                policy=PolicyConfig(), evaluation=EvaluationConfig(n_seeds=2, n_episodes=5),
        ...                steps=600, eval_every=200, seed=0)
        >>> spec.mode
        'decoupled'
    """

    dataset: DatasetRef
    distill: DistillConfig | None
    """D′ for the CVAE (Algorithm 1); ``None``: the CVAE trains on D_full (always so when coupled)."""
    cvae: CVAEConfig | CoupledCVAEConfig
    """The registry's pre-training (decoupled) or stock PLAS's in-loop warm-up (coupled baseline)."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    steps: int
    """Gradient steps of the PLAS run (coupled: the warm-up included, as d3rlpy counts them)."""
    eval_every: int = 0
    """Evaluate every this many policy steps (0: only at the end)."""
    seed: int = 0
    """Seed of network initialisation and batch sampling (the CVAE's is ``cvae.seed``)."""
    reuse_cvae: bool = True
    """Decoupled: take the CVAE from the registry (trained once per key, then reused). ``False``
    bypasses the registry: this run trains its own CVAE, publishes nothing and records no use
    (the no-reuse ablation, which measures what reuse saves)."""

    def __post_init__(self) -> None:
        c = "RunSpec"
        if not isinstance(self.dataset, DatasetRef):
            raise ConfigError(c, "dataset", "must be a DatasetRef", self.dataset)
        if self.distill is not None and not isinstance(self.distill, DistillConfig):
            raise ConfigError(c, "distill", "must be a DistillConfig or None", self.distill)
        if not isinstance(self.cvae, (CVAEConfig, CoupledCVAEConfig)):
            raise ConfigError(c, "cvae", "must be a CVAEConfig or a CoupledCVAEConfig", self.cvae)
        if isinstance(self.cvae, CoupledCVAEConfig) and self.distill is not None:
            raise ConfigError(c, "distill", "must be None for the coupled baseline (its CVAE trains on D_full)")
        if not isinstance(self.policy, PolicyConfig):
            raise ConfigError(c, "policy", "must be a PolicyConfig", self.policy)
        if not isinstance(self.evaluation, EvaluationConfig):
            raise ConfigError(c, "evaluation", "must be an EvaluationConfig", self.evaluation)
        number(c, "steps", self.steps, integer=True, ge=1)
        number(c, "eval_every", self.eval_every, integer=True, ge=0)
        number(c, "seed", self.seed, integer=True, ge=0)
        if not isinstance(self.reuse_cvae, bool):
            raise ConfigError(c, "reuse_cvae", "must be true or false", self.reuse_cvae)

    @property
    def mode(self) -> Literal["decoupled", "coupled"]:
        return "coupled" if isinstance(self.cvae, CoupledCVAEConfig) else "decoupled"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description (what a run record and a trial's user attrs store)."""
        return {
            "dataset": {
                "path": self.dataset.path,
                "task": self.dataset.task,
                "collect": None if self.dataset.collect is None else self.dataset.collect.to_dict(),
                "source": None if self.dataset.source is None else self.dataset.source.to_dict(),
                "holdout": None if self.dataset.holdout is None else self.dataset.holdout.to_dict(),
            },
            "distill": None if self.distill is None else self.distill.to_dict(),
            "cvae": self.cvae.to_dict(),
            "mode": self.mode,
            "policy": self.policy.to_dict(),
            "evaluation": self.evaluation.to_dict(),
            "steps": self.steps,
            "eval_every": self.eval_every,
            "seed": self.seed,
            "reuse_cvae": self.reuse_cvae,
        }
