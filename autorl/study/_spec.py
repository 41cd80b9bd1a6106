"""Study specs: YAML → a typed, validated :class:`StudySpec` (DESIGN.md §4).

A spec is data (``yaml.safe_load``, never ``eval``). Unknown keys, wrong types and
out-of-range values are rejected with the key's path, e.g. ``latent.delta: must be in (0, 1)``,
before anything touches a database.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

from autorl._db import HeartbeatSettings
from autorl._validate import choice, number
from autorl.data import HoldoutSplit, resolve_task
from autorl.distill import DistillConfig
from autorl.errors import AutorlError, SpecError
from autorl.latent import CVAEConfig, CVAENetworkConfig
from autorl.policy import EvaluationConfig, OPEConfig, PolicyConfig, usable_cores
from autorl.run import DatasetRef
from autorl.run._sections import ConfigSection, DatasetSpec, read_yaml, validate_model
from autorl.study._optuna import build_pruner, build_sampler
from autorl.study._space import ParamValue, is_searched, space_section

__all__ = [
    "BUDGET_PRESETS",
    "LATENT_PARAMS",
    "BudgetSpec",
    "CoupledSpec",
    "DatasetSpec",
    "EvaluationSpec",
    "KeepPolicies",
    "ObjectiveSpec",
    "OptunaComponentSpec",
    "StorageSpec",
    "StudySpec",
    "load_spec",
    "parse_spec",
    "validate_test_seeds",
]

BUDGET_PRESETS: dict[str, dict[str, Any]] = {
    # CI on 2 cores: minutes
    "smoke": {"policy_steps": 600, "eval_every": 200, "eval_seeds": 2, "eval_episodes": 5, "n_trials": 8},
    # a laptop: hours
    "cpu": {"policy_steps": 20_000, "eval_every": 2_000, "eval_seeds": 10, "eval_episodes": 10, "n_trials": 30},
    # the paper's protocol (Appendix A.3), for GPUs
    "paper": {"policy_steps": 500_000, "eval_every": 50_000, "eval_seeds": 10, "eval_episodes": 10, "n_trials": 50},
}
"""Budget defaults per preset; fields given in the spec override them."""

LATENT_PARAMS = ("delta", "window", "patience", "alpha")
"""The paper's latent settings (δ, W, P, α): suggested first, in this order, when searched."""

LATENT_DEFAULTS: dict[str, Any] = {"delta": 0.06, "window": 10_000, "patience": 2, "alpha": 0.5}
"""The paper's middle adaptive setting (Appendix A.3) and α = 0.5 (Section 4.3)."""

_CVAE_FIELDS = tuple(n for n in CVAEConfig.__dataclass_fields__ if n != "device")


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _latent_defaults(value: Any) -> Any:
    return {**LATENT_DEFAULTS, **value} if isinstance(value, Mapping) else value


class BudgetSpec(_Spec):
    """How much each trial and the whole study may spend."""

    preset: Literal["smoke", "cpu", "paper"] | None = None
    policy_steps: int | None = Field(default=None, ge=1)
    eval_every: int | None = Field(default=None, ge=1)
    eval_seeds: int | None = Field(default=None, ge=1)
    eval_episodes: int | None = Field(default=None, ge=1)
    n_trials: int | None = Field(default=None, ge=1)
    timeout: float | None = Field(default=None, gt=0)
    """Seconds; the study stops starting trials after this."""
    batch: int = Field(default=1, ge=1, le=1024)
    """K: trials each worker trains at once on the frozen decoders (1: one trial at a time, the
    d3rlpy path; > 1: :mod:`autorl.study._batched`, DESIGN.md §7)."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """Arithmetic of batched training (``batch`` > 1). ``auto``: bf16 where the hardware runs it
    natively (CPU with AMX or AVX-512-BF16, CUDA with bf16), else fp32. bf16 with fp32 master
    weights learned as fp32 did (benchmarks/batched.py --quality) and ran 1.5–2.4× faster on such
    CPUs, but 15× slower than fp32 on an AVX2-only CPU."""
    device: str = "cpu"
    """Torch device of batched training, e.g. ``cuda`` (the single-trial path uses the CPU)."""
    threads: int | Literal["auto"] = "auto"
    """Torch threads of each worker's training (CVAE, policy updates). ``auto``: the cores this
    process may run on (``os.sched_getaffinity``, so ``taskset`` and container limits count)
    divided among the local workers, at least 1; ``reproducible`` makes it 1 unless set."""
    reproducible: bool = False
    """One worker on fixed threads (``threads``, default 1), so that a seeded study gives identical
    trials run after run and on any machine (``--reproducible``)."""
    seeds_per_trial: int = Field(default=1, ge=1, le=1024)
    """S: training seeds per trial (``--seeds-per-trial``). Each trial trains S members of its
    configuration on its one CVAE, in one batch (``batch`` must be a multiple of S); member 0 uses
    the study's ``seed`` (so S = 1 is every earlier study), member j ≥ 1 a seed derived from the
    study seed, the trial number and j (:func:`~autorl.study.member_seeds`). The sampler and pruner
    see the members' values aggregated (``seed_aggregate``)."""
    seed_aggregate: Literal["mean", "median", "iqm"] = "mean"
    """How a trial's S per-seed values become its value (and each intermediate report): their
    mean, median, or interquartile mean (Agarwal et al. 2021; the mean of the middle 50%)."""

    @model_validator(mode="after")
    def _seeds(self) -> BudgetSpec:
        s, k = self.seeds_per_trial, self.batch
        if s > 1 and (k < s or k % s):
            fix = (
                f"set budget.batch to a multiple of {s} (e.g. {s * -(-k // s)})"
                if k >= s
                else (f"set budget.batch ≥ {s} (--batch {s})")
            )
            raise ValueError(f"seeds_per_trial: {s} seeds of a trial train as members of one batch of {k}; {fix}")
        return self

    @field_validator("threads", mode="before")
    @classmethod
    def _threads(cls, value: Any) -> Any:
        if value == "auto" and isinstance(value, str):
            return value
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 1024:
            raise ValueError(f"expected an integer from 1 to 1024, or auto (got {value!r})")
        return value

    def torch_threads(self, workers: int = 1) -> int:
        """The torch threads of one of ``workers`` local workers (see :attr:`threads`)."""
        if isinstance(self.threads, int):
            return self.threads
        if self.reproducible:
            return 1
        return max(1, usable_cores() // max(1, workers))

    def resolved(self, name: str) -> Any:
        """A field's value, else the preset's (``smoke`` when no preset is named)."""
        value = getattr(self, name)
        if value is not None:
            return value
        return BUDGET_PRESETS[self.preset or "smoke"].get(name)


def _evaluation_none(value: Any) -> Any:
    if value is None or (isinstance(value, str) and value.lower() == "none"):
        return {"env": False, "test_top_k": 0}
    return value


class EvaluationSpec(_Spec):
    """Held-out evaluation (DESIGN.md §8): tuning and test seeds are disjoint (Eimer et al. 2023).

    ``evaluation: none`` in the YAML: no simulator; trials are scored off-policy only
    (``objective: {kind: fqe}``) and nothing is tested on env seeds.
    """

    env: bool = True
    """Whether trials run in the environment (``false``: ``evaluation: none``)."""
    test_seeds: list[int] = Field(default_factory=lambda: list(range(100, 110)))
    """Env seeds the top trials are re-evaluated on when the study ends (never seen by pruning
    or the sampler); must not overlap the tuning seeds (``seed … seed + eval_seeds − 1``)."""
    test_episodes: int = Field(default=10, ge=1)
    """Episodes per test seed (the paper's 10 × 10 protocol)."""
    test_top_k: int = Field(default=5, ge=0)
    """How many of the best COMPLETE trials are tested at the end (0: none; ``autorl test`` any time)."""


class ObjectiveSpec(_Spec):
    """What a trial's value is: the env's mean evaluation reward, or d3rlpy FQE on held-out episodes."""

    kind: Literal["env", "fqe"] = "env"
    """``env``: the mean reward over the tuning seeds; ``fqe``: FQE's initial-state value on the held-out split."""
    holdout: float = Field(default=0.2, gt=0, lt=1)
    """``fqe``: fraction of D_full's episodes held out (by a seeded split) and never trained on."""
    split_seed: int = Field(default=0, ge=0)
    """``fqe``: seed of the held-out split."""
    fqe: Annotated[OPEConfig, ConfigSection(OPEConfig)] = Field(default_factory=OPEConfig)
    """``fqe``: d3rlpy FQE's settings (:class:`~autorl.policy.OPEConfig`: steps, learning_rate, n_critics, …)."""

    @property
    def split(self) -> HoldoutSplit | None:
        return HoldoutSplit(fraction=self.holdout, seed=self.split_seed) if self.kind == "fqe" else None


class OptunaComponentSpec(_Spec):
    """An Optuna sampler or pruner by class name with keyword arguments."""

    name: str
    kwargs: dict[str, Any] = Field(default_factory=dict)


class StorageSpec(_Spec):
    """Where the study lives and how workers coordinate (DESIGN.md §5)."""

    url: str | None = None
    """SQLAlchemy URL; default ``sqlite:///studies/<study name>.db``."""
    artifacts: str | None = None
    """Artifact store root (a directory); default ``studies/artifacts``."""
    heartbeat_interval: int = Field(default=30, ge=1)
    grace_period: int = Field(default=120, ge=1)
    max_retry: int = Field(default=2, ge=0)
    """Times a failed (e.g. killed) trial is re-queued."""
    keep_policies: Literal["all", "top-k", "none"] = "top-k"
    """Which COMPLETE trials keep their trained policy as an Optuna artifact (``.d3``, listed
    and downloadable in optuna-dashboard): every one, the ``keep_top_k`` best, or none."""
    keep_top_k: int = Field(default=5, ge=1)
    reuse_cvae: bool = True
    """Decoupled studies: each latent key's CVAE is trained once and reused by every trial that
    asks for it (the registry). ``false`` bypasses the registry: every trial trains its own CVAE
    on D′ and nothing is published; an ablation that measures what reuse saves (its ledger rows
    show no reuse), never a setting for real studies."""
    connect_timeout: float | None = Field(default=None, gt=0)
    """Seconds one database connection may take to open (PostgreSQL, MySQL) before it fails: the
    pre-start check then stops with one line, a running worker retries. ``None``:
    ``AUTORL_DB_CONNECT_TIMEOUT``, else 10 s."""
    connections: int | None = Field(default=None, ge=1)
    """Database server connections each process (every worker, and ``autorl optimize`` itself) holds
    at most, at its peak: Optuna's storage, its heartbeats, the registry and the ledger share them.
    A study of N workers needs at most ``connections × (N + 1)``. ``None``: ``AUTORL_DB_CONNECTIONS``,
    else 2. Through the gRPC proxy (``storage.proxy``) workers open short-lived connections instead."""
    proxy: str | None = None
    """``HOST:PORT`` of an ``autorl storage-proxy`` (Optuna's gRPC storage proxy) serving ``url``:
    workers' Optuna calls go through it, and each worker opens at most ``connections`` short-lived
    connections of its own (the registry, the ledger, heartbeats), none at rest. ``url`` still names
    the database. Needs ``pip install 'autorl[grpc]'``."""

    @field_validator("proxy")
    @classmethod
    def _proxy_address(cls, value: str | None) -> str | None:
        if value is not None:
            from autorl._optuna_compat import parse_proxy_address
            from autorl.errors import ConfigError

            try:
                parse_proxy_address(value)
            except ConfigError as exc:
                raise ValueError(exc.problem) from None
        return value

    @property
    def heartbeat(self) -> HeartbeatSettings:
        """The trial heartbeat settings :func:`autorl._optuna_compat.open_optuna_storage` takes."""
        return HeartbeatSettings(
            interval=self.heartbeat_interval, grace_period=self.grace_period, max_retry=self.max_retry
        )

    @property
    def keep(self) -> KeepPolicies:
        """The :class:`KeepPolicies` of ``keep_policies`` / ``keep_top_k``."""
        return KeepPolicies(mode=self.keep_policies, k=self.keep_top_k)


@dataclasses.dataclass(frozen=True, kw_only=True)
class KeepPolicies:
    """Which trials' trained policies a study keeps as artifacts.

    ``all``: every COMPLETE trial's; ``top-k``: those of the ``k`` best COMPLETE trials (a trial
    that leaves the top k loses its policy); ``none``: no policy is kept. PRUNED and FAILED
    trials never keep one.
    """

    mode: Literal["all", "top-k", "none"] = "top-k"
    k: int = 5

    def __post_init__(self) -> None:
        choice("KeepPolicies", "mode", self.mode, ("all", "top-k", "none"))
        number("KeepPolicies", "k", self.k, integer=True, ge=1)

    @property
    def keeps_any(self) -> bool:
        """Whether :func:`keep_policy` should be called at all."""
        return self.mode != "none"

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "k": self.k}


def validate_test_seeds(
    tuning: EvaluationConfig, test_seeds: Sequence[int], *, field: str = "evaluation.test_seeds"
) -> tuple[int, ...]:
    """``test_seeds`` as a tuple, checked: non-empty, distinct integers ≥ 0, none a tuning seed.

    Raises:
        SpecError: one line naming ``field``, e.g. ``evaluation.test_seeds: must be disjoint
            from the tuning seeds 0…9, got 5, 100 (5 is a tuning seed)``.
    """
    seeds = tuple(test_seeds)
    if not seeds:
        raise SpecError(f"{field}: must name at least one seed")
    bad = [s for s in seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
    if bad:
        raise SpecError(f"{field}: must be integers ≥ 0, got {', '.join(map(repr, bad))}")
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise SpecError(f"{field}: must be distinct, got {', '.join(map(str, dup))} more than once")
    shared = sorted(set(seeds) & set(tuning.seeds))
    if shared:
        lo, hi = tuning.seeds[0], tuning.seeds[-1]
        tuned = f"{lo}…{hi}" if hi != lo else str(lo)
        raise SpecError(
            f"{field}: must be disjoint from the tuning seeds {tuned}, got {', '.join(map(str, seeds))} "
            f"({', '.join(map(str, shared))} {'is a tuning seed' if len(shared) == 1 else 'are tuning seeds'})"
        )
    return seeds


class CoupledSpec(_Spec):
    """Tune stock d3rlpy PLAS instead: the baseline autorl is measured against (benchmarks/search.py).

    Each trial trains its own CVAE on D_full inside PLAS's warm-up (``warmup_fraction`` of its
    steps, Appendix A.3: 50%), then ``budget.policy_steps`` policy steps; so its first evaluation,
    and the pruner's first chance to stop it, comes after the warm-up. No distillation, no
    registry, no plateau rule: ``latent`` may search only the network fields
    (:data:`COUPLED_LATENT_FIELDS`), and ``budget.batch`` must be 1.
    """

    warmup_fraction: ParamValue = 0.5
    """Warm-up steps as a fraction of the run's total steps, in [0, 1): a value, or a distribution
    (``{type: float, low: 0.2, high: 0.6}``; the trial's param ``warmup_fraction``) that a careful user
    of stock PLAS would search. The policy steps stay ``budget.policy_steps`` whatever the warm-up,
    so trials compare equal policy progress."""

    @field_validator("warmup_fraction")
    @classmethod
    def _fraction(cls, value: Any) -> Any:
        from autorl.study._space import values_of

        for v in values_of(value):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1:
                raise ValueError(f"must be a fraction in [0, 1), or a distribution within it; got {v!r}")
        if isinstance(value, int):
            return float(value)
        return value


COUPLED_LATENT_FIELDS = tuple(f.name for f in dataclasses.fields(CVAENetworkConfig))
"""``latent`` keys a coupled study uses (the CVAE network both modes share); δ, W, P, α are ignored."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")


class StudySpec(_Spec):
    """One Optuna study over decoupled-PLAS policy/critic and latent settings."""

    name: str
    task: str
    seed: int = 0
    dataset: DatasetSpec = Field(default_factory=DatasetSpec)
    distill: Annotated[DistillConfig | None, ConfigSection(DistillConfig, exclude=("alpha",), nullable=True)] = Field(
        default_factory=DistillConfig
    )
    """Algorithm 1 (:class:`~autorl.distill.DistillConfig` fields but α, which is a latent setting);
    ``null``: no distillation, the CVAE trains on D_full."""
    latent: Annotated[
        dict[str, ParamValue],
        BeforeValidator(_latent_defaults),
        space_section((CVAEConfig, _CVAE_FIELDS), (DistillConfig, ("alpha",))),
    ] = Field(default_factory=lambda: dict(LATENT_DEFAULTS))
    """:class:`~autorl.latent.CVAEConfig` fields and α: literals or distributions (δ, W, P, α are the paper's)."""
    policy: Annotated[dict[str, ParamValue], space_section((PolicyConfig, None))] = Field(default_factory=dict)
    """:class:`~autorl.policy.PolicyConfig` fields: literals or distributions (the policy/critic search space)."""
    budget: BudgetSpec = Field(default_factory=BudgetSpec)
    evaluation: Annotated[EvaluationSpec, BeforeValidator(_evaluation_none)] = Field(default_factory=EvaluationSpec)
    objective: ObjectiveSpec = Field(default_factory=ObjectiveSpec)
    sampler: OptunaComponentSpec = Field(default_factory=lambda: OptunaComponentSpec(name="TPESampler"))
    pruner: OptunaComponentSpec = Field(default_factory=lambda: OptunaComponentSpec(name="MedianPruner"))
    storage: StorageSpec = Field(default_factory=StorageSpec)
    coupled: CoupledSpec | None = None
    """Set: every trial is stock (coupled) PLAS, the baseline; ``None``: autorl's decoupled trials."""
    base_dir: str = "."
    """Directory that relative paths resolve against (default: the current directory)."""

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not _NAME.match(v):
            raise ValueError("must be 1–100 characters of letters, digits, '_', '-', '.'")
        return v

    @field_validator("task")
    @classmethod
    def _task(cls, v: str) -> str:
        try:
            return resolve_task(v).name
        except AutorlError as exc:
            raise ValueError(str(exc)) from None

    @model_validator(mode="after")
    def _test_seeds(self) -> StudySpec:
        tuning = EvaluationConfig(n_seeds=int(self.budget.resolved("eval_seeds")), n_episodes=1, seed=self.seed)
        try:
            validate_test_seeds(tuning, self.evaluation.test_seeds)
        except SpecError as exc:
            raise ValueError(str(exc)) from None
        return self

    @model_validator(mode="after")
    def _objective(self) -> StudySpec:
        if not self.evaluation.env and self.objective.kind != "fqe":
            raise ValueError(
                "evaluation: none leaves nothing to score a trial with; add objective: {kind: fqe} "
                "(off-policy evaluation on held-out episodes)"
            )
        if not self.evaluation.env and self.evaluation.test_top_k:
            raise ValueError("evaluation.test_top_k: needs a simulator; set 0 with evaluation env: false")
        if self.objective.kind == "fqe" and self.pruner.name == "WilcoxonPruner":
            raise ValueError(
                "pruner: WilcoxonPruner pairs env episodes; an fqe objective reports one value, use MedianPruner"
            )
        if self.objective.kind == "fqe" and self.coupled is not None:
            raise ValueError("objective.kind: fqe is for autorl's decoupled trials; remove coupled or use kind: env")
        return self

    @model_validator(mode="after")
    def _outputs(self) -> StudySpec:
        """Rules that span sections, checked here so a spec that cannot finish is refused before
        anything runs (held-out tests read the kept policies of the top trials)."""
        k = self.evaluation.test_top_k
        if not k:
            return self
        storage = self.storage
        if storage.keep_policies == "none":
            raise ValueError(
                f"evaluation.test_top_k: {k} trials are tested on held-out seeds, but storage.keep_policies: none "
                "keeps no policy to test; set evaluation.test_top_k: 0 or keep_policies: top-k"
            )
        if storage.keep_policies == "top-k" and k > storage.keep_top_k:
            raise ValueError(
                f"evaluation.test_top_k: {k} trials are tested on held-out seeds, but storage.keep_top_k: "
                f"{storage.keep_top_k} keeps only that many policies; set test_top_k ≤ keep_top_k"
            )
        n_trials = int(self.budget.resolved("n_trials"))
        if k > n_trials:
            raise ValueError(
                f"evaluation.test_top_k: {k} trials are tested on held-out seeds, but budget.n_trials: {n_trials} "
                "runs fewer; set test_top_k ≤ n_trials"
            )
        return self

    @model_validator(mode="after")
    def _coupled(self) -> StudySpec:
        if self.coupled is None:
            return self
        if self.budget.batch != 1:
            raise ValueError(
                f"budget.batch: a coupled study trains each trial's own CVAE, so it runs one at a time; "
                f"set batch: 1 (got {self.budget.batch})"
            )
        for name in self.searched_latent():
            if name not in COUPLED_LATENT_FIELDS:
                raise ValueError(
                    f"latent.{name}: a coupled study has no registry or plateau rule to search; "
                    f"search only {', '.join(COUPLED_LATENT_FIELDS)} (or remove coupled)"
                )
        return self

    @model_validator(mode="after")
    def _components(self) -> StudySpec:
        try:
            build_sampler(self.sampler, seed=self.seed)
            build_pruner(self.pruner)
        except SpecError as exc:
            raise ValueError(str(exc)) from None
        return self

    # -- resolved paths ----------------------------------------------------------------------
    def path(self, p: str) -> Path:
        q = Path(os.path.expanduser(p))
        return q if q.is_absolute() else Path(self.base_dir) / q

    @property
    def dataset_path(self) -> Path:
        return self.path(self.dataset.path or f"studies/data/{self.name}.h5")

    @property
    def storage_url(self) -> str:
        if self.storage.url:
            return self.storage.url
        return f"sqlite:///{self.path(f'studies/{self.name}.db')}"

    @property
    def artifacts_dir(self) -> Path:
        return self.path(self.storage.artifacts or "studies/artifacts")

    @property
    def cache_dir(self) -> Path:
        return self.artifacts_dir / "distill-cache"

    def searched_latent(self) -> list[str]:
        return [n for n in self.latent_order() if is_searched(self.latent[n])]

    def latent_order(self) -> list[str]:
        """Latent keys in suggestion order: δ, W, P, α, then the others as the spec lists them."""
        return [n for n in LATENT_PARAMS if n in self.latent] + [n for n in self.latent if n not in LATENT_PARAMS]

    @property
    def dataset_ref(self) -> DatasetRef:
        """D_full as the run layer takes it."""
        return DatasetRef(
            path=str(self.dataset_path),
            task=self.task,
            collect=self.dataset.collect,
            source=self.dataset.source,
            holdout=self.objective.split,
            fingerprint=self.dataset.fingerprint,
        )

    def with_compute(
        self,
        *,
        batch: int | None = None,
        precision: str | None = None,
        device: str | None = None,
        threads: int | str | None = None,
        reproducible: bool | None = None,
        seeds_per_trial: int | None = None,
    ) -> StudySpec:
        """A copy with the budget's batch size, precision, device, threads, reproducible mode or
        seeds per trial replaced (``--batch`` etc.)."""
        given = (
            ("batch", batch),
            ("precision", precision),
            ("device", device),
            ("threads", threads),
            ("reproducible", reproducible),
            ("seeds_per_trial", seeds_per_trial),
        )
        changes = {k: v for k, v in given if v is not None}
        if not changes:
            return self
        data = self.model_dump(mode="json")
        data["budget"] = {**data["budget"], **changes}
        return parse_spec(data, source="options")

    def with_overrides(self, **changes: Any) -> StudySpec:
        """A copy with top-level fields replaced (re-validated)."""
        data = self.model_dump()
        data.update(changes)
        return parse_spec(data, source="<overrides>")


# pydantic names union members in error locations; they mean nothing to a user
_UNION_TAGS = {
    "float",
    "int",
    "str",
    "bool",
    "none",
    "list[int]",
    "categorical",
    "function-after[_check(), FloatParam]",
    "function-after[_check(), IntParam]",
    "tagged-union[FloatParam,IntParam,CategoricalParam]",
}

_MESSAGES: Mapping[str, Callable[[dict[str, Any]], str]] = {
    "extra_forbidden": lambda ctx: "unknown key (remove it or check its spelling)",
}


def _hidden(part: str) -> bool:
    return part in _UNION_TAGS or part.startswith(("function-", "[key]"))


def parse_spec(data: Any, *, source: str = "<spec>", base_dir: str | None = None) -> StudySpec:
    """Validate plain data into a :class:`StudySpec`.

    Raises:
        SpecError: one line, ``<source>: <key path>: <problem>``.
    """
    if not isinstance(data, dict):
        raise SpecError(f"{source}: a study spec must be a mapping, got {type(data).__name__}")
    return validate_model(StudySpec, data, source=source, base_dir=base_dir, hidden=_hidden, messages=_MESSAGES)


def load_spec(path: str | os.PathLike[str]) -> StudySpec:
    """Read a YAML study spec; relative paths in it resolve against the current directory.

    Example:
        >>> spec = load_spec("studies/quickstart.yaml")  # doctest: +SKIP
    """
    p, data = read_yaml(path, what="study spec")
    return parse_spec(data, source=str(p), base_dir=".")
