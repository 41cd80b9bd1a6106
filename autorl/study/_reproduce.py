"""The paper's five-configuration reproduction (Section 4.3, Section 5, Appendices A.3 and B).

This module owns ``autorl reproduce``'s driver. It *drives* runs and writes the results table;
it draws nothing (the figures live in :mod:`autorl.report._paper`, which reads the
:class:`ReproduceResult` this module returns).

**The five configurations** (Section 4.3), on the hybrid data scheme, for a total budget of
``T`` gradient steps and a warm-up ``w = warmup_fraction · T`` (Appendix A.3: 50 %):

* ``baseline`` — stock coupled d3rlpy PLAS on D_full: ``w`` CVAE warm-up steps, then
  ``T − w`` policy steps (``train_policy(..., latent=CoupledCVAEConfig(...), steps=T)``);
* ``fixed`` — Decoupled (Fixed): a CVAE pre-trained on D′ (Algorithm 1 with α = 0.5) for
  exactly ``w`` updates (``CVAEConfig(fixed_steps=w)``), frozen;
* ``adaptive-3-5k``, ``adaptive-6-10k``, ``adaptive-10-15k`` — Adaptive (δ, W) with P = 2 on
  D′ (Algorithm 2, lines 1–14), stopped on a reconstruction-loss plateau. **Cap**: an adaptive
  run also stops at ``cvae_max_steps`` updates, by default the baseline's warm-up ``w``, so no
  decoupled CVAE ever trains longer than the coupled baseline's (the paper states no cap).

Every configuration then trains the policy for the same ``T − w`` steps on D_full and is
evaluated with the same environment seeds (Appendix A.3: 10 seeds × 10 episodes). At budgets
below the paper's, W is multiplied by the scale's ``window_scale`` (rounded, at least 1); the
results record the W actually used next to the paper's.

**Beyond the paper.** ``train_seeds = N`` trains N independent policies *and* CVAEs per
configuration (training seed ``s`` seeds both); the table adds the interquartile mean, a 95 %
stratified-bootstrap interval (each training seed a stratum) and a test against the baseline:
Welch's t on the N per-training-seed means when N ≥ 2, else a Mann–Whitney U on the per-eval-
seed means, which measures evaluation variability of one trained policy only (the paper's own
situation: "we did not perform a formal statistical significance test", Appendix A.3).

**Artifacts and resume.** CVAEs come from the :class:`~autorl.latent.CVAERegistry`, so a rerun
(or another configuration with the same key) reuses them, and each run records whether it
did. Each (configuration, training seed) result is written atomically to
``<out>/<task>-<scale>/runs/<name>-seed<s>.json`` with a key over everything that determines
it; a rerun skips runs whose file has the current key. The reproduction spec is its own YAML
schema under a top-level ``reproduce:`` key (see :class:`ReproduceSpec`).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import io
import json
import math
import multiprocessing as mp
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from autorl._fs import atomic_write_text, sha256_json
from autorl.data import resolve_task
from autorl.distill import DEFAULT_KS
from autorl.errors import AutorlError, SpecError
from autorl.stats import bootstrap_ci, iqm, mann_whitney, percent_change, welch_t

if TYPE_CHECKING:
    from autorl.data import OfflineDataset
    from autorl.distill import DistillConfig, DistillResult, KSweepConfig, KSweepResult
    from autorl.latent import CVAEConfig
    from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig

__all__ = [
    "BASELINE",
    "CONFIGURATION_NAMES",
    "CONSERVATIVE",
    "SCALES",
    "ConfigurationPlan",
    "ConfigurationSummary",
    "ReproducePlan",
    "ReproduceResult",
    "ReproduceSpec",
    "RunResult",
    "adaptive_name",
    "load_reproduce_spec",
    "parse_reproduce_spec",
    "pending_runs",
    "plan_reproduction",
    "read_run",
    "reproduce",
    "results_markdown",
    "run_correlations",
    "run_path",
    "scaled_window",
    "summarize_runs",
    "with_runs",
    "write_results",
    "write_run",
]

SCALES = ("smoke", "cpu", "paper")
"""Budget presets: CI minutes on 2 cores, under an hour on a laptop, the paper's protocol."""
BASELINE = "baseline"
"""Name of the coupled PLAS baseline (Section 4.3, configuration 1)."""
FIXED = "fixed"
"""Name of Decoupled (Fixed) (Section 4.3, configuration 2)."""
CONSERVATIVE = "adaptive-3-5k"
"""The conservative adaptive setting (δ = 3 %, W = 5k) the speed-ups are measured against (Appendix B)."""
CONFIGURATION_NAMES = (BASELINE, FIXED, "adaptive-3-5k", "adaptive-6-10k", "adaptive-10-15k")
"""The paper's five configurations, in the order of Section 4.3 and Figure 2."""
RUN_SCHEMA = 1
"""Version of a run file's layout (part of the run key, so a layout change reruns)."""
RESULTS_SCHEMA = 1
"""Version of ``results.json``'s layout."""
MANN_WHITNEY_SCOPE = (
    "evaluation variability only: one trained policy per configuration (N = 1), the test compares "
    "its per-eval-seed mean rewards with the baseline's; it says nothing about training variability"
)
WELCH_SCOPE = "training variability: per-training-seed mean rewards (N independent policies and CVAEs each)"
_CURVE_POINTS = 400  # loss-curve points kept per run file (block means of the artifact's history)

Kind = Literal["coupled", "fixed", "adaptive"]
Log = Callable[[str], None]


def adaptive_name(delta: float, window: int) -> str:
    """``adaptive-<δ in %>-<W in thousands>k``, from the paper's (unscaled) W.

    Example:
        >>> adaptive_name(0.06, 10_000), adaptive_name(0.1, 15_000), adaptive_name(0.025, 2_500)
        ('adaptive-6-10k', 'adaptive-10-15k', 'adaptive-2.5-2.5k')
    """
    return f"adaptive-{round(delta * 100, 6):g}-{window / 1000:g}k"


# ==========================================================================================
# The reproduction spec (YAML under ``reproduce:``)
# ==========================================================================================
class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DataSpec(_Model):
    """How D_full is obtained at one scale: loaded from ``path``, collected there first if missing."""

    behaviour: Literal["scripted", "ddpg-her"] = "scripted"
    """``scripted`` controllers (fast, not the paper's) or DDPG+HER expert/medium (Section 4.2)."""
    episodes: int = Field(ge=1)
    """Episodes to collect (Table 1's sizes at ``paper`` scale)."""
    seed: int = Field(default=0, ge=0)
    path: str | None = None
    """HDF5 file; default ``studies/data/reproduce-<name>-<scale>.h5``."""
    timesteps: int | None = Field(default=None, ge=1)
    """``ddpg-her`` only: cap on the behaviour agents' training timesteps."""
    workers: int | None = Field(default=None, ge=1)
    """Rollout processes (default: the run's ``workers``)."""


class EvalSpec(_Model):
    """Evaluation protocol (Appendix A.3: 10 env seeds × 10 episodes)."""

    seeds: int = Field(default=10, ge=1)
    episodes: int = Field(default=10, ge=1)
    seed: int = Field(default=0, ge=0)
    """First env seed; every configuration and training seed uses the same seeds."""
    vectorization: Literal["auto", "sync", "async"] = "sync"
    """Sub-envs in this process (``sync``, the default: the worker processes already fill the cores)."""
    n_envs: int | None = Field(default=None, ge=1)


class ScaleSpec(_Model):
    """One budget: total steps, window scaling, data size, evaluation and K scaling."""

    total_steps: int = Field(ge=2)
    """T: the baseline's warm-up + policy steps; every configuration's policy gets T − warm-up."""
    window_scale: float = Field(gt=0, le=1)
    """W used = max(1, round(W_paper · window_scale)) (1.0 at the paper's budget)."""
    cvae_max_steps: int | None = Field(default=None, ge=1)
    """Cap of the adaptive CVAE runs; default the baseline's warm-up steps."""
    k_scale: float = Field(default=1.0, gt=0, le=1)
    """Algorithm 1's K and the K sweep's Ks are multiplied by this (rounded, at least 2)."""
    eval_every: int = Field(default=0, ge=0)
    """Periodic evaluations every this many policy steps (0: only the final one)."""
    eval: EvalSpec = Field(default_factory=EvalSpec)
    dataset: DataSpec


class AdaptiveSpec(_Model):
    """One adaptive setting (δ, W) at the paper's scale (Section 4.3, configuration 3)."""

    delta: float = Field(gt=0, lt=1)
    """Plateau threshold δ on the relative improvement Δ (Equation 8)."""
    window: int = Field(ge=1)
    """The paper's W in updates (scaled by ``window_scale`` below the paper's budget)."""


class DistillSettings(_Model):
    """Algorithm 1 settings other than α."""

    k: int = Field(default=2000, ge=2)
    """K at the paper's scale (Appendix C); multiplied by the scale's ``k_scale``."""
    w_tq: float = Field(default=1.0, ge=0)
    w_saco: float = Field(default=1.0, ge=0)
    tau: float = Field(default=0.05, gt=0)
    min_length: int = Field(default=2, ge=1)


class KSweepSettings(_Model):
    """The K-sensitivity analysis of Appendix C (Figure 5)."""

    enabled: bool = True
    ks: tuple[int, ...] = DEFAULT_KS
    """Ks at the paper's scale; multiplied by the scale's ``k_scale``."""
    n_neighbors: int = Field(default=50, ge=1)
    grid_size: int = Field(default=50, ge=1)
    max_points: int = Field(default=20_000, ge=2)

    @field_validator("ks")
    @classmethod
    def _ks(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or any(k < 2 for k in v):
            raise ValueError("must be a non-empty list of integers ≥ 2")
        return v


class CVAESettings(_Model):
    """The CVAE shared by every configuration (d3rlpy's PLAS defaults, Appendix A.3)."""

    learning_rate: float = Field(default=1e-4, gt=0)
    beta: float = Field(default=0.5, ge=0)
    hidden_units: tuple[int, ...] = (256, 256)

    @field_validator("hidden_units")
    @classmethod
    def _hidden(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or any(h < 1 for h in v):
            raise ValueError("must be a non-empty list of integers ≥ 1")
        return v


class StorageSettings(_Model):
    """Where the CVAE registry lives."""

    url: str = "sqlite:///studies/reproduce.db"
    """SQLAlchemy URL of the registry database."""
    artifacts: str = "studies/artifacts"
    """Artifact store root (CVAE payloads; the distillation cache goes under ``distill-cache``)."""


_PAPER_ADAPTIVE = (
    AdaptiveSpec(delta=0.03, window=5_000),
    AdaptiveSpec(delta=0.06, window=10_000),
    AdaptiveSpec(delta=0.10, window=15_000),
)


class ReproduceSpec(_Model):
    """A reproduction of Section 4.3 for one task, at the budgets of ``scales``.

    Example:
        >>> spec = parse_reproduce_spec({"reproduce": {
        ...     "name": "reach", "task": "FetchReachDense",
        ...     "scales": {"smoke": {"total_steps": 600, "window_scale": 0.004,
        ...                          "dataset": {"episodes": 200}}}}})
        >>> [c.name for c in plan_reproduction(spec, "smoke").configurations]
        ['baseline', 'fixed', 'adaptive-3-5k', 'adaptive-6-10k', 'adaptive-10-15k']
        >>> parse_reproduce_spec({"reproduce": {"name": "r", "task": "FetchReachDense",
        ...     "scales": {"smoke": {"total_steps": 1, "window_scale": 0.1, "dataset": {"episodes": 2}}}}})
        Traceback (most recent call last):
        ...
        autorl.errors.SpecError: <spec>: scales.smoke.total_steps: must be ≥ 2
    """

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")
    """Short name (file names: data, run directories)."""
    task: str
    """Fetch task (short name or Gymnasium id)."""
    seed: int = Field(default=0, ge=0)
    """Training seed s uses ``seed + s`` for the CVAE, the policy and batch sampling."""
    alpha: float = Field(default=0.5, gt=0, le=1)
    """Distillation ratio α of D′ (Section 4.3, Stage 1)."""
    warmup_fraction: float = Field(default=0.5, gt=0, lt=1)
    """The baseline's warm-up share of T (Appendix A.3: 50 %)."""
    patience: int = Field(default=2, ge=1)
    """P of every adaptive setting (Section 4.3: P = 2)."""
    adaptive: tuple[AdaptiveSpec, ...] = _PAPER_ADAPTIVE
    """The adaptive settings; the first is the conservative one speed-ups are measured against."""
    distill: DistillSettings = Field(default_factory=DistillSettings)
    k_sweep: KSweepSettings = Field(default_factory=KSweepSettings)
    cvae: CVAESettings = Field(default_factory=CVAESettings)
    policy: dict[str, Any] = Field(default_factory=dict)
    """Literal :class:`~autorl.policy.PolicyConfig` fields (default: d3rlpy's, as the paper)."""
    storage: StorageSettings = Field(default_factory=StorageSettings)
    output: str = "dashboards/results"
    """Results root; a run writes ``<output>/<task>-<scale>/``."""
    scales: dict[Literal["smoke", "cpu", "paper"], ScaleSpec]
    base_dir: str = "."
    """Directory relative paths resolve against."""

    @field_validator("task")
    @classmethod
    def _task(cls, v: str) -> str:
        try:
            return resolve_task(v).name
        except AutorlError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("adaptive")
    @classmethod
    def _adaptive(cls, v: tuple[AdaptiveSpec, ...]) -> tuple[AdaptiveSpec, ...]:
        if not v:
            raise ValueError("must list at least one (delta, window) setting")
        names = [adaptive_name(a.delta, a.window) for a in v]
        if len(set(names)) != len(names):
            raise ValueError(f"settings must be distinct, got {', '.join(names)}")
        return v

    @field_validator("scales")
    @classmethod
    def _scales(cls, v: dict[str, ScaleSpec]) -> dict[str, ScaleSpec]:
        if not v:
            raise ValueError("must define at least one of smoke, cpu, paper")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> ReproduceSpec:
        from autorl.policy import PolicyConfig

        try:
            PolicyConfig(**self.policy)
        except TypeError as exc:
            raise ValueError(f"policy: {exc}") from None
        except SpecError as exc:
            raise ValueError(f"policy.{str(exc).removeprefix('PolicyConfig.')}") from None
        for scale, s in self.scales.items():
            warmup = round(self.warmup_fraction * s.total_steps)
            if warmup < 1 or warmup >= s.total_steps:
                raise ValueError(f"scales.{scale}.total_steps: warm-up {warmup} must leave ≥ 1 policy step and be ≥ 1")
            cap = s.cvae_max_steps or warmup
            for a in self.adaptive:
                w = scaled_window(a.window, s.window_scale)
                if (self.patience + 1) * w > cap:
                    raise ValueError(
                        f"scales.{scale}.window_scale: {adaptive_name(a.delta, a.window)} uses W = {w}, which "
                        f"needs ≥ (P + 1)·W = {(self.patience + 1) * w} CVAE steps to stop on a plateau, "
                        f"but the cap is {cap}; lower window_scale or raise total_steps / cvae_max_steps"
                    )
        return self

    # -- resolved paths ----------------------------------------------------------------------
    def path(self, p: str) -> Path:
        """``p`` resolved against :attr:`base_dir` (``~`` expanded)."""
        q = Path(os.path.expanduser(p))
        return q if q.is_absolute() else Path(self.base_dir) / q

    def dataset_path(self, scale: str) -> Path:
        s = self.scale(scale)
        return self.path(s.dataset.path or f"studies/data/reproduce-{self.name}-{scale}.h5")

    @property
    def storage_url(self) -> str:
        url = self.storage.url
        prefix = "sqlite:///"
        if url.startswith(prefix) and not url.startswith(prefix + "/") and url != prefix + ":memory:":
            return prefix + str(self.path(url[len(prefix) :]))
        return url

    @property
    def artifacts_dir(self) -> Path:
        return self.path(self.storage.artifacts)

    @property
    def cache_dir(self) -> Path:
        return self.artifacts_dir / "distill-cache"

    def scale(self, scale: str) -> ScaleSpec:
        """The settings of ``scale``; :class:`SpecError` when the spec does not define it."""
        if scale not in SCALES:
            raise SpecError(f"scale: must be one of {', '.join(SCALES)}, got {scale!r}")
        s = self.scales.get(scale)  # type: ignore[call-overload]
        if s is None:
            raise SpecError(f"scales.{scale}: this spec defines only {', '.join(self.scales)}")
        return s  # type: ignore[no-any-return]


def scaled_window(window: int, scale: float) -> int:
    """W at a reduced budget: ``max(1, round(window · scale))``."""
    return max(1, round(window * scale))


def _scaled_k(k: int, scale: float) -> int:
    return max(2, round(k * scale))


_PYDANTIC_MESSAGES: dict[str, Callable[[dict[str, Any]], str]] = {
    "greater_than_equal": lambda c: f"must be ≥ {c['ge']}",
    "greater_than": lambda c: f"must be > {c['gt']}",
    "less_than_equal": lambda c: f"must be ≤ {c['le']}",
    "less_than": lambda c: f"must be < {c['lt']}",
    "extra_forbidden": lambda c: "unknown key (remove it or check its spelling)",
    "missing": lambda c: "required",
}


def _format(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(
            str(x)
            for x in err["loc"]
            if not (isinstance(x, str) and (x == "[key]" or x.startswith(("function-", "literal["))))
        )
        make = _PYDANTIC_MESSAGES.get(err["type"])
        msg = make(err.get("ctx", {})) if make else str(err["msg"]).removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)  # model validators name the key path themselves
    return "; ".join(dict.fromkeys(parts))


def parse_reproduce_spec(data: Any, *, source: str = "<spec>", base_dir: str | None = None) -> ReproduceSpec:
    """Validate ``{"reproduce": {...}}`` into a :class:`ReproduceSpec`.

    Raises:
        SpecError: one line, ``<source>: <key path>: <problem>`` (paths relative to ``reproduce``).
    """
    if not isinstance(data, dict) or set(data) != {"reproduce"}:
        raise SpecError(f"{source}: a reproduction spec is a mapping with the single top-level key 'reproduce'")
    body = data["reproduce"]
    if not isinstance(body, dict):
        raise SpecError(f"{source}: reproduce: must be a mapping, got {type(body).__name__}")
    if base_dir is not None:
        body = {**body, "base_dir": base_dir}
    try:
        return ReproduceSpec.model_validate(body)
    except ValidationError as exc:
        raise SpecError(f"{source}: {_format(exc)}") from None


def load_reproduce_spec(path: str | os.PathLike[str]) -> ReproduceSpec:
    """Read a reproduction spec (``studies/reproduce-<task>.yaml``); paths resolve against the cwd."""
    p = Path(path)
    if not p.is_file():
        raise SpecError(f"{p}: no such reproduction spec")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise SpecError(f"{p}: not valid YAML{where}") from None
    return parse_reproduce_spec(data, source=str(p), base_dir=".")


# ==========================================================================================
# The plan: what each configuration trains (pure)
# ==========================================================================================
@dataclass(frozen=True, kw_only=True)
class ConfigurationPlan:
    """One of the five configurations at one scale (Section 4.3)."""

    name: str
    """``baseline``, ``fixed`` or ``adaptive-<δ%>-<W>k``."""
    kind: Kind
    label: str
    """The paper's name, e.g. ``Adaptive (6%, W=10k)``."""
    cvae_data: Literal["D_full", "D′"]
    """What the CVAE trains on (the coupled baseline's on D_full, the decoupled ones on D′)."""
    delta: float | None = None
    window: int | None = None
    """W actually used (scaled)."""
    window_paper: int | None = None
    """The paper's W."""
    patience: int | None = None
    cvae_fixed_steps: int | None = None
    """``fixed``: exactly this many CVAE updates (the baseline's warm-up)."""
    cvae_max_steps: int | None = None
    """Adaptive: the cap (stop reason ``max_steps``)."""

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True, kw_only=True)
class ReproducePlan:
    """Everything a reproduction at one scale runs, resolved from the spec (pure data)."""

    name: str
    task: str
    scale: str
    seed: int
    total_steps: int
    warmup_steps: int
    """The baseline's CVAE warm-up (``warmup_fraction · T``)."""
    policy_steps: int
    """Policy steps of every configuration (T − warm-up)."""
    warmup_fraction: float
    window_scale: float
    alpha: float
    k: int
    """Algorithm 1's K for D′ at this scale."""
    eval_every: int
    evaluation: dict[str, Any]
    """:class:`~autorl.policy.EvaluationConfig` fields."""
    policy: dict[str, Any]
    """:class:`~autorl.policy.PolicyConfig` fields."""
    cvae: dict[str, Any]
    """learning_rate, beta, hidden_units of every CVAE."""
    distill: dict[str, Any]
    """:class:`~autorl.distill.DistillConfig` fields (α and K included)."""
    k_sweep: dict[str, Any] | None
    """:class:`~autorl.distill.KSweepConfig` fields (Ks scaled), or None when disabled."""
    configurations: tuple[ConfigurationPlan, ...]
    conservative: str
    """The adaptive configuration speed-ups are measured against (Appendix B)."""

    def configuration(self, name: str) -> ConfigurationPlan:
        for c in self.configurations:
            if c.name == name:
                return c
        raise KeyError(name)

    def evaluation_config(self) -> EvaluationConfig:
        from autorl.policy import EvaluationConfig

        return EvaluationConfig(**self.evaluation)

    def policy_config(self) -> PolicyConfig:
        from autorl.policy import PolicyConfig

        return PolicyConfig(**self.policy)

    def distill_config(self) -> DistillConfig:
        from autorl.distill import DistillConfig

        return DistillConfig(**self.distill)

    def k_sweep_config(self) -> KSweepConfig | None:
        from autorl.distill import DistillConfig, KSweepConfig

        if self.k_sweep is None:
            return None
        d = dict(self.k_sweep)
        return KSweepConfig(
            ks=tuple(d["ks"]),
            distill=DistillConfig(**d["distill"]),
            n_neighbors=d["n_neighbors"],
            grid_size=d["grid_size"],
            max_points=d["max_points"],
            seed=d["seed"],
        )

    def train_seed(self, s: int) -> int:
        """The CVAE/policy seed of training seed index ``s``."""
        return self.seed + s

    def coupled_config(self) -> CoupledCVAEConfig:
        """The baseline's in-loop CVAE (stock d3rlpy PLAS warm-up)."""
        from autorl.policy import CoupledCVAEConfig

        return CoupledCVAEConfig(
            warmup_fraction=self.warmup_fraction,
            hidden_units=tuple(self.cvae["hidden_units"]),
            learning_rate=self.cvae["learning_rate"],
            beta=self.cvae["beta"],
        )

    def cvae_config(self, name: str, s: int) -> CVAEConfig:
        """The decoupled CVAE of configuration ``name`` and training seed index ``s``."""
        from autorl.latent import CVAEConfig

        c = self.configuration(name)
        if c.kind == "coupled":
            raise ValueError("the baseline's CVAE trains inside PLAS (coupled_config)")
        common: dict[str, Any] = {
            "learning_rate": self.cvae["learning_rate"],
            "beta": self.cvae["beta"],
            "hidden_units": tuple(self.cvae["hidden_units"]),
            "batch_size": int(self.policy.get("batch_size", 100)),  # the coupled CVAE's batches are PLAS's
            "seed": self.train_seed(s),
        }
        if c.kind == "fixed":
            return CVAEConfig(fixed_steps=c.cvae_fixed_steps, **common)
        assert c.delta is not None and c.window is not None and c.patience is not None
        return CVAEConfig(delta=c.delta, window=c.window, patience=c.patience, max_steps=c.cvae_max_steps, **common)

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "configurations"}
        d["configurations"] = [c.to_dict() for c in self.configurations]
        return d


def plan_reproduction(spec: ReproduceSpec, scale: str) -> ReproducePlan:
    """Resolve the five configurations of Section 4.3 at ``scale`` (no I/O).

    T = ``total_steps``; the baseline warms up for ``round(warmup_fraction · T)`` steps
    (d3rlpy's own rounding via :meth:`CoupledCVAEConfig.resolve_warmup`); ``fixed`` trains
    its CVAE for exactly that many; the adaptive settings use the scaled W, patience P and
    the cap ``cvae_max_steps`` (default: the warm-up).
    """
    s = spec.scale(scale)
    total = s.total_steps
    warmup = round(spec.warmup_fraction * total)
    cap = s.cvae_max_steps or warmup
    confs = [
        ConfigurationPlan(
            name=BASELINE, kind="coupled", label="PLAS baseline (coupled)", cvae_data="D_full", cvae_fixed_steps=warmup
        ),
        ConfigurationPlan(name=FIXED, kind="fixed", label="Decoupled (Fixed)", cvae_data="D′", cvae_fixed_steps=warmup),
    ]
    for a in spec.adaptive:
        confs.append(
            ConfigurationPlan(
                name=adaptive_name(a.delta, a.window),
                kind="adaptive",
                label=f"Adaptive ({round(a.delta * 100, 6):g}%, W={a.window / 1000:g}k)",
                cvae_data="D′",
                delta=float(a.delta),
                window=scaled_window(a.window, s.window_scale),
                window_paper=a.window,
                patience=spec.patience,
                cvae_max_steps=cap,
            )
        )
    k = _scaled_k(spec.distill.k, s.k_scale)
    distill = {
        "alpha": spec.alpha,
        "k": k,
        "w_tq": spec.distill.w_tq,
        "w_saco": spec.distill.w_saco,
        "tau": spec.distill.tau,
        "min_length": spec.distill.min_length,
        "seed": spec.seed,
    }
    sweep: dict[str, Any] | None = None
    if spec.k_sweep.enabled:
        ks = sorted({_scaled_k(x, s.k_scale) for x in spec.k_sweep.ks})
        sweep = {
            "ks": ks,
            "distill": distill,
            "n_neighbors": spec.k_sweep.n_neighbors,
            "grid_size": spec.k_sweep.grid_size,
            "max_points": max(spec.k_sweep.max_points, spec.k_sweep.n_neighbors + 1),
            "seed": spec.seed,
        }
    return ReproducePlan(
        name=spec.name,
        task=spec.task,
        scale=scale,
        seed=spec.seed,
        total_steps=total,
        warmup_steps=warmup,
        policy_steps=total - warmup,
        warmup_fraction=spec.warmup_fraction,
        window_scale=s.window_scale,
        alpha=spec.alpha,
        k=k,
        eval_every=s.eval_every,
        evaluation={
            "n_seeds": s.eval.seeds,
            "n_episodes": s.eval.episodes,
            "seed": s.eval.seed,
            "vectorization": s.eval.vectorization,
            "n_envs": s.eval.n_envs,
        },
        policy=dict(spec.policy),
        cvae={
            "learning_rate": spec.cvae.learning_rate,
            "beta": spec.cvae.beta,
            "hidden_units": list(spec.cvae.hidden_units),
        },
        distill=distill,
        k_sweep=sweep,
        configurations=tuple(confs),
        conservative=adaptive_name(spec.adaptive[0].delta, spec.adaptive[0].window),
    )


# ==========================================================================================
# Run results: one (configuration, training seed), one atomic JSON file
# ==========================================================================================
@dataclass(frozen=True, kw_only=True, eq=False)
class RunResult:
    """What one (configuration, training seed) run produced and cost."""

    name: str
    """Configuration name."""
    seed_index: int
    """Training seed index s (0 … N − 1)."""
    seed: int
    """The CVAE/policy seed actually used (``spec.seed + s``)."""
    run_key: str
    """sha256 over everything that determines this run (the resume check)."""
    eval_seeds: tuple[int, ...]
    per_seed: tuple[float, ...]
    """Mean episode reward of each evaluation seed (the paper's per-seed averages)."""
    episode_rewards: tuple[tuple[float, ...], ...]
    success_rate: float
    cvae_key: str | None
    """Registry key (None for the coupled baseline)."""
    cvae_reused: bool
    """The registry loaded an artifact trained earlier instead of training it."""
    cvae_steps: int
    cvae_seconds: float
    """The CVAE's training cost (recorded by the registry; the warm-up time for the baseline)."""
    cvae_stop_reason: str
    """``plateau``, ``max_steps``, ``fixed``, or ``coupled`` (the baseline's warm-up)."""
    final_recon_loss: float | None
    """Mean reconstruction loss over the last window (None for the coupled baseline)."""
    plateau_checks: tuple[dict[str, Any], ...] = ()
    """Algorithm 2's checks: step, mu_prev, mu_curr, delta, counter."""
    loss_curve: dict[str, Any] = field(default_factory=dict)
    """``{"every": n, "recon": [...]}``: block means of the reconstruction loss."""
    policy_steps: int = 0
    warmup_steps: int = 0
    policy_seconds: float = 0.0
    eval_seconds: float = 0.0
    wall_seconds: float = 0.0
    final_losses: dict[str, float] = field(default_factory=dict)
    finished_at: float = 0.0

    @property
    def reward_mean(self) -> float:
        """Mean of the per-eval-seed means (Appendix A.3)."""
        return float(np.mean(self.per_seed))

    @property
    def reward_std(self) -> float:
        """Population std of the per-eval-seed means (Appendix A.3)."""
        return float(np.std(self.per_seed))

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["schema"] = RUN_SCHEMA
        d["eval_seeds"] = list(self.eval_seeds)
        d["per_seed"] = list(self.per_seed)
        d["episode_rewards"] = [list(r) for r in self.episode_rewards]
        d["plateau_checks"] = [dict(c) for c in self.plateau_checks]
        d["reward_mean"] = self.reward_mean
        d["reward_std"] = self.reward_std
        return _finite(d)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunResult:
        d = dict(data)
        if d.pop("schema", None) != RUN_SCHEMA:
            raise ValueError("run file schema mismatch")
        d.pop("reward_mean", None)
        d.pop("reward_std", None)
        d["eval_seeds"] = tuple(int(x) for x in d["eval_seeds"])
        d["per_seed"] = tuple(_float(x) for x in d["per_seed"])
        d["episode_rewards"] = tuple(tuple(_float(x) for x in r) for r in d["episode_rewards"])
        d["plateau_checks"] = tuple(dict(c) for c in d.get("plateau_checks", ()))
        return cls(**d)


def _float(x: Any) -> float:
    """A JSON number back to float (``null``, written for NaN, becomes NaN)."""
    return float("nan") if x is None else float(x)


def _finite(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf become None, tuples become lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj


def run_path(out_dir: str | os.PathLike[str], name: str, seed_index: int) -> Path:
    """``<out_dir>/runs/<name>-seed<s>.json``."""
    return Path(out_dir) / "runs" / f"{name}-seed{seed_index}.json"


def write_run(out_dir: str | os.PathLike[str], run: RunResult) -> Path:
    """Write ``run`` atomically (temp file + rename: an interrupted write leaves no file)."""
    path = run_path(out_dir, run.name, run.seed_index)
    atomic_write_text(path, json.dumps(run.to_dict(), indent=1) + "\n")
    return path


def read_run(
    out_dir: str | os.PathLike[str], name: str, seed_index: int, *, run_key: str | None = None
) -> RunResult | None:
    """The finished run, or None when missing, unreadable, or made with a different ``run_key``."""
    path = run_path(out_dir, name, seed_index)
    try:
        run = RunResult.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, TypeError, KeyError):
        return None
    if run_key is not None and run.run_key != run_key:
        return None
    return run


def run_key(plan: ReproducePlan, name: str, s: int, *, dataset_fingerprint: str, subset_key: str) -> str:
    """Key of one run over everything that determines it (what a resume compares)."""
    c = plan.configuration(name)
    doc = {
        "schema": RUN_SCHEMA,
        "task": plan.task,
        "configuration": c.to_dict(),
        "seed": plan.train_seed(s),
        "total_steps": plan.total_steps,
        "policy_steps": plan.policy_steps,
        "warmup_fraction": plan.warmup_fraction,
        "policy": plan.policy,
        "cvae": plan.cvae,
        "evaluation": plan.evaluation,
        "eval_every": plan.eval_every,
        "dataset": dataset_fingerprint,
        "subset": None if c.kind == "coupled" else subset_key,
    }
    return sha256_json(_finite(doc))


def pending_runs(
    out_dir: str | os.PathLike[str], keys: Mapping[tuple[str, int], str]
) -> tuple[dict[tuple[str, int], RunResult], list[tuple[str, int]]]:
    """Split ``{(name, s): run_key}`` into finished runs (file with the same key) and the rest.

    Example:
        >>> done, todo = pending_runs("/nonexistent", {("baseline", 0): "k"})
        >>> done, todo
        ({}, [('baseline', 0)])
    """
    done: dict[tuple[str, int], RunResult] = {}
    todo: list[tuple[str, int]] = []
    for (name, s), key in keys.items():
        run = read_run(out_dir, name, s, run_key=key)
        if run is None:
            todo.append((name, s))
        else:
            done[(name, s)] = run
    return done, todo


# ==========================================================================================
# The table maths (pure)
# ==========================================================================================
@dataclass(frozen=True, kw_only=True)
class ConfigurationSummary:
    """One row of the results table: a configuration over its training seeds."""

    name: str
    train_seeds: tuple[int, ...]
    """Training seed indices that contributed."""
    reward_mean: float
    """Mean over training seeds of each policy's mean over eval seeds (the paper's statistic at N = 1)."""
    reward_std: float
    """The paper's std (over the per-eval-seed means), averaged over training seeds: evaluation spread."""
    reward_std_train: float | None
    """Sample std (ddof = 1) of the per-training-seed means: training spread (None at N = 1)."""
    per_train_seed: tuple[float, ...]
    """Mean reward of each training seed's policy."""
    change_vs_baseline_pct: float | None
    """100 · (reward − baseline) / |baseline| (positive: better; Fetch rewards are negative)."""
    std_change_vs_baseline_pct: float | None
    """100 · (std − baseline std) / baseline std: positive means *less* stable (Section 5.1)."""
    success_rate: float
    cvae_steps: float
    """Mean CVAE updates over training seeds (the baseline's warm-up for the baseline)."""
    cvae_steps_per_seed: tuple[int, ...]
    cvae_seconds: float
    """Mean CVAE training seconds (the registry's recorded cost, also when reused)."""
    cvae_reused: tuple[bool, ...]
    """Per training seed: whether the registry reused the artifact."""
    cvae_stop_reasons: tuple[str, ...]
    final_recon_loss: float | None
    """Mean over training seeds (None for the coupled baseline: d3rlpy does not report it)."""
    iqm: float
    """Interquartile mean of the pooled per-eval-seed means (rliable)."""
    ci95: tuple[float, float]
    """95 % stratified bootstrap CI of the mean: each training seed is a stratum of eval-seed means."""
    ci95_train: tuple[float, float] | None
    """95 % t-interval over the per-training-seed means (None at N = 1)."""
    test: dict[str, Any] | None
    """``{name, statistic, p_value, n, scope}`` against the baseline (None for the baseline)."""
    speedup_vs_conservative: float | None = None
    """Conservative setting's mean CVAE steps / this one's (adaptive settings only; Appendix B)."""
    speedup_seconds_vs_conservative: float | None = None
    """Same in CVAE seconds."""

    @property
    def stability_change_pct(self) -> float | None:
        """The paper's "stability": the reduction in std, −std_change (Section 5.2)."""
        return None if self.std_change_vs_baseline_pct is None else -self.std_change_vs_baseline_pct

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["stability_change_pct"] = self.stability_change_pct
        return _finite(d)  # type: ignore[no-any-return]


def _t_interval(x: Sequence[float], confidence: float = 0.95) -> tuple[float, float] | None:
    from scipy import stats

    a = np.asarray(x, dtype=np.float64)
    if a.size < 2:
        return None
    half = float(stats.t.ppf(0.5 + confidence / 2, a.size - 1)) * float(a.std(ddof=1)) / math.sqrt(a.size)
    m = float(a.mean())
    return (m - half, m + half)


def _test(runs: Sequence[RunResult], base: Sequence[RunResult]) -> dict[str, Any] | None:
    if not runs or not base:
        return None
    with warnings.catch_warnings():  # identical samples: SciPy warns and returns NaN (→ null)
        warnings.simplefilter("ignore", RuntimeWarning)
        if len(runs) >= 2 and len(base) >= 2:
            a = [r.reward_mean for r in runs]
            b = [r.reward_mean for r in base]
            res = welch_t(a, b)
            scope = WELCH_SCOPE
        else:
            a = list(runs[0].per_seed)
            b = list(base[0].per_seed)
            res = mann_whitney(a, b)
            scope = MANN_WHITNEY_SCOPE
    return {"name": res.test, "statistic": res.statistic, "p_value": res.p_value, "n": [len(a), len(b)], "scope": scope}


def summarize_runs(
    runs: Sequence[RunResult],
    *,
    order: Sequence[str] | None = None,
    baseline: str = BASELINE,
    conservative: str | None = CONSERVATIVE,
    rng: np.random.Generator,
    n_resamples: int = 2000,
) -> tuple[ConfigurationSummary, ...]:
    """The results table: one :class:`ConfigurationSummary` per configuration (Section 5).

    Args:
        runs: finished runs (any configurations, any training seeds).
        order: configuration order of the rows (default: first appearance); names without runs
            are left out.
        baseline: the configuration changes and tests are relative to.
        conservative: the adaptive configuration speed-ups are relative to (Appendix B).
        rng: the only source of randomness (the bootstrap).
        n_resamples: bootstrap replicates.

    Example:
        >>> r = lambda n, s, v: RunResult(name=n, seed_index=s, seed=s, run_key="", eval_seeds=(0, 1),
        ...     per_seed=v, episode_rewards=((v[0],), (v[1],)), success_rate=0.0, cvae_key=None,
        ...     cvae_reused=False, cvae_steps=10, cvae_seconds=1.0, cvae_stop_reason="fixed",
        ...     final_recon_loss=None)
        >>> rows = summarize_runs([r("baseline", 0, (-10.0, -10.0)), r("fixed", 0, (-8.0, -8.0))],
        ...                       rng=np.random.default_rng(0))
        >>> rows[1].change_vs_baseline_pct
        20.0
    """
    by_name: dict[str, list[RunResult]] = {}
    for run in runs:
        by_name.setdefault(run.name, []).append(run)
    for lst in by_name.values():
        lst.sort(key=lambda r: r.seed_index)
    names = [n for n in (order or list(by_name)) if n in by_name]
    base = by_name.get(baseline, [])
    base_mean = float(np.mean([r.reward_mean for r in base])) if base else None
    base_std = float(np.mean([r.reward_std for r in base])) if base else None
    cons = by_name.get(conservative or "", [])
    cons_steps = float(np.mean([r.cvae_steps for r in cons])) if cons else None
    cons_secs = float(np.mean([r.cvae_seconds for r in cons])) if cons else None

    rows = []
    for name in names:
        rs = by_name[name]
        means = [r.reward_mean for r in rs]
        mean = float(np.mean(means))
        std = float(np.mean([r.reward_std for r in rs]))
        pooled = np.concatenate([np.asarray(r.per_seed, dtype=np.float64) for r in rs])
        steps = float(np.mean([r.cvae_steps for r in rs]))
        secs = float(np.mean([r.cvae_seconds for r in rs]))
        recon = [r.final_recon_loss for r in rs if r.final_recon_loss is not None]
        adaptive = name.startswith("adaptive-")
        rows.append(
            ConfigurationSummary(
                name=name,
                train_seeds=tuple(r.seed_index for r in rs),
                reward_mean=mean,
                reward_std=std,
                reward_std_train=float(np.std(means, ddof=1)) if len(means) >= 2 else None,
                per_train_seed=tuple(means),
                change_vs_baseline_pct=None if base_mean is None else percent_change(mean, base_mean),
                std_change_vs_baseline_pct=None
                if base_std is None or base_std == 0
                else 100.0 * (std - base_std) / base_std,
                success_rate=float(np.mean([r.success_rate for r in rs])),
                cvae_steps=steps,
                cvae_steps_per_seed=tuple(r.cvae_steps for r in rs),
                cvae_seconds=secs,
                cvae_reused=tuple(r.cvae_reused for r in rs),
                cvae_stop_reasons=tuple(r.cvae_stop_reason for r in rs),
                final_recon_loss=float(np.mean(recon)) if len(recon) == len(rs) else None,
                iqm=iqm(pooled),
                ci95=bootstrap_ci([list(r.per_seed) for r in rs], n_resamples=n_resamples, rng=rng),
                ci95_train=_t_interval(means),
                test=None if name == baseline else _test(rs, base),
                speedup_vs_conservative=cons_steps / steps if adaptive and cons_steps and steps > 0 else None,
                speedup_seconds_vs_conservative=cons_secs / secs if adaptive and cons_secs and secs > 0 else None,
            )
        )
    return tuple(rows)


def run_correlations(runs: Sequence[RunResult]) -> dict[str, Any]:
    """Spearman correlations over the decoupled runs (one point per configuration × training seed).

    ``recon_vs_reward`` tests Section 5.2's claim that a lower reconstruction loss does not mean
    a better policy (a negative ρ means lower loss went with higher reward);
    ``cvae_steps_vs_reward`` relates the reward to how long the CVAE trained.
    """
    from scipy import stats

    dec = [r for r in runs if r.final_recon_loss is not None and math.isfinite(r.final_recon_loss)]
    out: dict[str, Any] = {"n_runs": len(dec)}
    pairs = {
        "recon_vs_reward": [float(r.final_recon_loss or 0.0) for r in dec],
        "cvae_steps_vs_reward": [float(r.cvae_steps) for r in dec],
    }
    rewards = [r.reward_mean for r in dec]
    for name, xs in pairs.items():
        if len(dec) < 3 or len(set(xs)) < 2 or len(set(rewards)) < 2:
            out[name] = None
            continue
        res = stats.spearmanr(xs, rewards)
        out[name] = {"rho": float(res.statistic), "p_value": float(res.pvalue)}
    return out


# ==========================================================================================
# The result and its table files
# ==========================================================================================
@dataclass(frozen=True, kw_only=True, eq=False)
class ReproduceResult:
    """A finished (or partial) reproduction at one scale: the plan, the runs, the table."""

    plan: ReproducePlan
    train_seeds: int
    """N: training seeds per configuration."""
    configurations: tuple[ConfigurationSummary, ...]
    runs: tuple[RunResult, ...]
    out_dir: Path
    """``<output>/<task>-<scale>``: table, run files and figures."""
    dataset: dict[str, Any]
    """D_full: path, fingerprint, episodes, transitions, behaviour policy."""
    distilled: dict[str, Any]
    """D′: distilled-subset key, episodes, transitions, α, K."""
    k_sweep: KSweepResult | None = None
    k_sweep_error: str | None = None
    """Why the K sweep failed (the table is still written)."""
    resumed_runs: int = 0
    """Runs loaded from their files (finished before this call)."""
    new_runs: int = 0
    failed_runs: tuple[str, ...] = ()
    """``name-seed<s>: error`` for runs that raised (a rerun retries them)."""
    seconds: float = 0.0
    command: str | None = None

    @property
    def complete(self) -> bool:
        """Every configuration has all N training seeds."""
        return len(self.runs) == self.train_seeds * len(self.plan.configurations)

    def raise_for_failures(self) -> None:
        """Raise :class:`~autorl.errors.AutorlError` naming the failed runs, if any."""
        if self.failed_runs:
            raise AutorlError(
                f"{len(self.failed_runs)} run(s) failed ({'; '.join(self.failed_runs)}); the {len(self.runs)} "
                f"finished runs and the table are in {self.out_dir}, and a rerun retries the failed ones"
            )

    def summary(self, name: str) -> ConfigurationSummary:
        for c in self.configurations:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        """The ``results.json`` document."""
        plan = self.plan
        trained = sum(1 for r in self.runs if r.cvae_key is not None and not r.cvae_reused)
        reused = sum(1 for r in self.runs if r.cvae_key is not None and r.cvae_reused)
        confs = []
        for c in self.configurations:
            p = plan.configuration(c.name)
            confs.append(
                {
                    **c.to_dict(),
                    "label": p.label,
                    "kind": p.kind,
                    "cvae_data": p.cvae_data,
                    "delta": p.delta,
                    "window": p.window,
                    "window_paper": p.window_paper,
                    "patience": p.patience,
                    "cvae_fixed_steps": p.cvae_fixed_steps,
                    "cvae_max_steps": p.cvae_max_steps,
                    "policy_steps": plan.policy_steps,
                }
            )
        doc = {
            "schema": RESULTS_SCHEMA,
            "task": plan.task,
            "scale": plan.scale,
            "train_seeds": self.train_seeds,
            "complete": self.complete,
            "command": self.command,
            "protocol": {
                "total_steps": plan.total_steps,
                "baseline_warmup_steps": plan.warmup_steps,
                "policy_steps": plan.policy_steps,
                "window_scale": plan.window_scale,
                "adaptive_cap": f"cvae_max_steps = {plan.configurations[-1].cvae_max_steps} "
                "(default: the baseline's warm-up; the paper states no cap)",
                "evaluation": plan.evaluation,
                "eval_every": plan.eval_every,
                "conservative": plan.conservative,
                "reward_statistic": "mean ± std over the per-eval-seed mean rewards (Appendix A.3), averaged "
                "over training seeds",
                "ci95": "stratified bootstrap of the mean (2000 resamples), each training seed a stratum of "
                "per-eval-seed means; ci95_train: t-interval over per-training-seed means (N ≥ 2)",
                "test": "Welch's t on per-training-seed means when N ≥ 2; Mann–Whitney U on per-eval-seed "
                "means when N = 1 (evaluation variability only)",
                "std_change": "std_change_vs_baseline_pct > 0 means a higher std (less stable); "
                "stability_change_pct is its negative, the paper's 'stability improvement'",
            },
            "plan": plan.to_dict(),
            "dataset": self.dataset,
            "distilled": self.distilled,
            "configurations": confs,
            "cvae_artifacts": {
                "trained": trained,
                "reused": reused,
                "note": "reused = loaded from the CVAE registry instead of trained (e.g. by a rerun); "
                "counted over runs executed, including earlier sessions' runs",
            },
            "resume": {"resumed_runs": self.resumed_runs, "new_runs": self.new_runs, "failed": list(self.failed_runs)},
            "compute": {
                "runs_wall_seconds": sum(r.wall_seconds for r in self.runs),
                "cvae_seconds": sum(r.cvae_seconds for r in self.runs),
                "policy_seconds": sum(r.policy_seconds for r in self.runs),
                "eval_seconds": sum(r.eval_seconds for r in self.runs),
                "note": "summed over the runs in the table, whichever call ran them (seconds: this call only)",
            },
            "correlations": run_correlations(self.runs),
            "k_sweep": None if self.k_sweep is None else self.k_sweep.to_dict(),
            "k_sweep_error": self.k_sweep_error,
            "seconds": self.seconds,
        }
        return _finite(doc)  # type: ignore[no-any-return]


_CSV_COLUMNS = (
    "name",
    "label",
    "reward_mean",
    "reward_std",
    "reward_std_train",
    "change_vs_baseline_pct",
    "std_change_vs_baseline_pct",
    "stability_change_pct",
    "success_rate",
    "cvae_steps",
    "cvae_seconds",
    "final_recon_loss",
    "iqm",
    "ci95_lo",
    "ci95_hi",
    "test",
    "p_value",
    "speedup_vs_conservative",
    "window",
    "window_paper",
    "delta",
    "cvae_reused",
)


def _csv(doc: Mapping[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(_CSV_COLUMNS), lineterminator="\n")
    w.writeheader()
    for c in doc["configurations"]:
        test = c.get("test") or {}
        row = {k: c.get(k) for k in _CSV_COLUMNS if k in c}
        row["ci95_lo"], row["ci95_hi"] = (c["ci95"] or [None, None])[:2]
        row["test"] = test.get("name")
        row["p_value"] = test.get("p_value")
        row["cvae_reused"] = ";".join(str(bool(x)).lower() for x in c["cvae_reused"])
        w.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return buf.getvalue()


def _f(x: float | None, fmt: str = ".3f", signed: bool = False) -> str:
    if x is None:
        return "–"
    return format(x, ("+" if signed else "") + fmt)


def results_markdown(doc: Mapping[str, Any]) -> str:
    """The Markdown table of a ``results.json`` document (what ``results.md`` holds)."""
    p = doc["protocol"]
    ev = p["evaluation"]
    n = doc["train_seeds"]
    lines = [
        f"# {doc['task']} — {doc['scale']} scale ({n} training seed{'s' if n != 1 else ''})",
        "",
        f"T = {p['total_steps']} steps: baseline warm-up {p['baseline_warmup_steps']}, policy {p['policy_steps']} "
        f"steps for every configuration; W × {p['window_scale']:g}; {p['adaptive_cap']}; evaluation "
        f"{ev['n_seeds']} seeds × {ev['n_episodes']} episodes (seeds from {ev['seed']}).",
        f"Data: {doc['dataset'].get('episodes')} {doc['dataset'].get('behaviour_policy')} episodes "
        f"({doc['dataset'].get('transitions')} transitions); D′: {doc['distilled'].get('episodes')} episodes "
        f"(α = {doc['distilled'].get('alpha')}, K = {doc['distilled'].get('k')}).",
        "",
        "| configuration | W used | reward (mean ± std) | Δ vs baseline | Δ std | success | CVAE steps | "
        "CVAE s | final recon | IQM | 95% CI | test vs baseline (p) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in doc["configurations"]:
        test = c.get("test")
        t = "–" if not test else f"{'Welch t' if test['name'] == 'welch_t' else 'M-W U'} p={_f(test['p_value'])}"
        ci = c.get("ci95") or [None, None]
        reused = " (reused)" if c["cvae_reused"] and all(c["cvae_reused"]) else ""
        lines.append(
            f"| {c['name']} | {c['window'] if c['window'] is not None else '–'} "
            f"| {_f(c['reward_mean'])} ± {_f(c['reward_std'])} "
            f"| {_f(c['change_vs_baseline_pct'], '.2f', True)}% | {_f(c['std_change_vs_baseline_pct'], '.1f', True)}% "
            f"| {_f(c['success_rate'], '.2f')} | {c['cvae_steps']:.0f}{reused} | {_f(c['cvae_seconds'], '.1f')} "
            f"| {_f(c['final_recon_loss'], '.4f')} | {_f(c['iqm'])} | [{_f(ci[0])}, {_f(ci[1])}] | {t} |"
        )
    speed = [
        f"{c['name']} {c['speedup_vs_conservative']:.2f}×"
        for c in doc["configurations"]
        if c.get("speedup_vs_conservative") is not None and c["name"] != p["conservative"]
    ]
    lines += [
        "",
        "Δ std > 0 means a higher std than the baseline (less stable). Baseline CVAE steps are its coupled "
        "warm-up on D_full (its reconstruction loss is not reported by d3rlpy's PLAS).",
    ]
    if speed:
        lines.append(f"CVAE-step speed-up vs {p['conservative']}: {', '.join(speed)}.")
    if n == 1:
        lines.append(f"Tests: {MANN_WHITNEY_SCOPE}.")
    else:
        lines.append(f"Tests: Welch's t, {WELCH_SCOPE}.")
    art, res = doc.get("cvae_artifacts", {}), doc.get("resume", {})
    lines.append(
        f"CVAE artifacts: {art.get('trained', 0)} trained, {art.get('reused', 0)} reused from the registry; runs: "
        f"{res.get('resumed_runs', 0)} resumed from their files, {res.get('new_runs', 0)} run now"
        + (f", {len(res['failed'])} failed" if res.get("failed") else "")
        + "."
    )
    cor = doc.get("correlations") or {}
    if cor.get("recon_vs_reward"):
        rv, sv = cor["recon_vs_reward"], cor.get("cvae_steps_vs_reward") or {}
        lines.append(
            f"Spearman over the {cor['n_runs']} decoupled runs: final recon loss vs reward ρ = {rv['rho']:+.2f} "
            f"(p = {rv['p_value']:.3g}; negative: lower loss, higher reward)"
            + (f"; CVAE steps vs reward ρ = {sv['rho']:+.2f} (p = {sv['p_value']:.3g})" if sv else "")
            + "."
        )
    seeds = max((len(c["per_train_seed"]) for c in doc["configurations"]), default=0)
    if seeds:
        head = " | ".join(f"seed {i}" for i in range(seeds))
        lines += [
            "",
            "Per training seed (mean reward of each seed's policy; CVAE steps and stop reason):",
            "",
            f"| configuration | {head} | std over seeds | 95% t-interval over seeds | CVAE steps per seed |",
            "|---|" + "---|" * seeds + "---|---|---|",
        ]
        for c in doc["configurations"]:
            vals = [_f(v) for v in c["per_train_seed"]] + ["–"] * (seeds - len(c["per_train_seed"]))
            ci_t = c.get("ci95_train")
            steps = ", ".join(
                f"{n} ({why})" for n, why in zip(c["cvae_steps_per_seed"], c["cvae_stop_reasons"], strict=False)
            )
            lines.append(
                f"| {c['name']} | {' | '.join(vals)} | {_f(c.get('reward_std_train'))} "
                f"| {'–' if not ci_t else f'[{_f(ci_t[0])}, {_f(ci_t[1])}]'} | {steps} |"
            )
    if doc.get("command"):
        lines += ["", f"Command: `{doc['command']}`"]
    return "\n".join(lines) + "\n"


def write_results(result: ReproduceResult) -> dict[str, Path]:
    """Write ``results.json``, ``results.csv`` and ``results.md`` atomically into ``result.out_dir``."""
    doc = result.to_dict()
    out = result.out_dir
    paths = {"json": out / "results.json", "csv": out / "results.csv", "markdown": out / "results.md"}
    atomic_write_text(paths["json"], json.dumps(doc, indent=2, ensure_ascii=False) + "\n")
    atomic_write_text(paths["csv"], _csv(doc))
    atomic_write_text(paths["markdown"], results_markdown(doc))
    return paths


# ==========================================================================================
# The driver
# ==========================================================================================
@dataclass(frozen=True, kw_only=True)
class _Job:
    """Everything a worker process needs for one run (plain, picklable values)."""

    plan: ReproducePlan
    name: str
    seed_index: int
    run_key: str
    dataset_path: str
    cache_dir: str
    storage_url: str
    artifacts_dir: str
    out_dir: str


_DATASETS: dict[str, Any] = {}
_EVALUATORS: dict[str, Any] = {}


def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def _dataset(path: str) -> OfflineDataset:
    from autorl.data import load_dataset

    if path not in _DATASETS:
        _DATASETS[path] = load_dataset(path)
    ds: OfflineDataset = _DATASETS[path]
    return ds


def _evaluator(plan: ReproducePlan) -> Any:
    from autorl.policy import PolicyEvaluator

    key = json.dumps([plan.task, plan.evaluation], sort_keys=True)
    if key not in _EVALUATORS:
        _EVALUATORS[key] = PolicyEvaluator(plan.task, plan.evaluation_config())
    return _EVALUATORS[key]


def _close_evaluators() -> None:
    for ev in _EVALUATORS.values():
        with contextlib.suppress(Exception):  # closing must never mask the run's own error
            ev.close()
    _EVALUATORS.clear()


def _curve(history: Mapping[str, Any], points: int = _CURVE_POINTS) -> dict[str, Any]:
    every = int(history.get("every", 1)) or 1
    recon = [float(v) for v in history.get("recon", [])]
    if len(recon) > points:
        group = math.ceil(len(recon) / points)
        recon = [float(np.mean(recon[i : i + group])) for i in range(0, len(recon), group)]
        every *= group
    return {"every": every, "recon": recon}


def _execute(job: _Job) -> RunResult:
    """Run one (configuration, training seed): registry CVAE → PLAS on D_full → evaluation."""
    import torch

    from autorl.distill import distill_dataset
    from autorl.latent import CVAERegistry
    from autorl.policy import train_policy

    torch.set_num_threads(1)
    started = time.perf_counter()
    plan = job.plan
    conf = plan.configuration(job.name)
    seed = plan.train_seed(job.seed_index)
    ds = _dataset(job.dataset_path)
    evaluator = _evaluator(plan)
    common: dict[str, Any] = {
        "config": plan.policy_config(),
        "eval_every": plan.eval_every,
        "evaluation": plan.evaluation_config(),
        "seed": seed,
        "evaluator": evaluator,
        "num_threads": 1,
    }
    if conf.kind == "coupled":
        tr = train_policy(ds, latent=plan.coupled_config(), steps=plan.total_steps, **common)
        cvae: dict[str, Any] = {
            "cvae_key": None,
            "cvae_reused": False,
            "cvae_steps": tr.warmup_steps,
            "cvae_seconds": tr.warmup_seconds,
            "cvae_stop_reason": "coupled",
            "final_recon_loss": None,
        }
    else:
        subset = distill_dataset(ds, plan.distill_config(), cache_dir=job.cache_dir, progress=False)
        consumer = f"reproduce/{plan.name}-{plan.scale}/{job.name}/seed{job.seed_index}"
        with CVAERegistry(job.storage_url, job.artifacts_dir) as registry:
            reg = registry.get_or_train(
                plan.cvae_config(job.name, job.seed_index),
                subset.dataset,
                consumer=consumer,
                source_key=subset.cache_key,
                progress=False,
            )
        meta = reg.artifact.metadata
        cvae = {
            "cvae_key": reg.key,
            "cvae_reused": reg.reused,
            "cvae_steps": reg.steps,
            "cvae_seconds": reg.seconds,
            "cvae_stop_reason": reg.stop_reason,
            "final_recon_loss": reg.final_recon_loss,
            "plateau_checks": tuple(
                {k: c.get(k) for k in ("step", "mu_prev", "mu_curr", "delta", "counter")}
                for c in meta.get("plateau_checks", [])
            ),
            "loss_curve": _curve(meta.get("loss_history", {})),
        }
        tr = train_policy(ds, latent=reg.artifact, steps=plan.policy_steps, **common)
    ev = tr.final_eval
    if ev is None:  # pragma: no cover - train_policy always evaluates at the end here
        raise AutorlError(f"{job.name} seed {job.seed_index}: training ended without an evaluation")
    run = RunResult(
        name=job.name,
        seed_index=job.seed_index,
        seed=seed,
        run_key=job.run_key,
        eval_seeds=tuple(ev.seeds),
        per_seed=tuple(float(x) for x in ev.per_seed),
        episode_rewards=tuple(tuple(float(x) for x in row) for row in ev.episode_rewards),
        success_rate=ev.success_rate,
        policy_steps=tr.policy_steps,
        warmup_steps=tr.warmup_steps,
        policy_seconds=tr.policy_seconds,
        eval_seconds=tr.eval_seconds,
        wall_seconds=time.perf_counter() - started,
        final_losses=dict(tr.final_losses),
        finished_at=time.time(),
        **cvae,
    )
    write_run(job.out_dir, run)
    return run


def _prepare_dataset(spec: ReproduceSpec, scale: str, *, workers: int, progress: bool, log: Log) -> Path:
    """Load D_full's path, collecting the dataset there first when the file is missing."""
    from autorl.data import collect_dataset, save_dataset, scripted_behaviours

    path = spec.dataset_path(scale)
    if path.exists():
        return path
    d = spec.scale(scale).dataset
    log(f"collecting {d.episodes} {d.behaviour} episodes of {spec.task} into {path}")
    extra: dict[str, Any] = {"reproduce": f"{spec.name}-{scale}"}
    behaviours: Any
    if d.behaviour == "scripted":
        behaviours = scripted_behaviours(spec.task)
        extra["note"] = "scripted controllers: not the paper's DDPG+HER protocol (Section 4.2)"
    else:
        from autorl.data._ddpg_her import DDPGHERConfig, ddpg_her_behaviours

        cfg = DDPGHERConfig() if d.timesteps is None else DDPGHERConfig(total_timesteps=d.timesteps)
        behaviours = ddpg_her_behaviours(spec.task, cfg, out_dir=path.with_name(path.stem + "-agents"))
    ds = collect_dataset(
        task=spec.task,
        behaviours=behaviours,
        n_episodes=d.episodes,
        seed=d.seed,
        behaviour_policy=d.behaviour,
        workers=d.workers or workers,
        progress=progress,
        extra=extra,
    )
    save_dataset(ds, path)
    return path


def _k_sweep(
    plan: ReproducePlan, ds: OfflineDataset, *, out_dir: Path, cache_dir: Path, log: Log
) -> tuple[KSweepResult | None, str | None]:
    """Figure 5's sweep, cached in ``k_sweep.json`` by its config and the dataset fingerprint."""
    from autorl.distill import KSweepResult, sweep_k

    cfg = plan.k_sweep_config()
    if cfg is None:
        return None, None
    path = out_dir / "k_sweep.json"
    fp = ds.fingerprint()
    try:
        cached = KSweepResult.from_dict(json.loads(path.read_text()))
        if cached.source_fingerprint == fp and cached.config.to_dict() == cfg.to_dict():
            return cached, None
    except (OSError, ValueError, KeyError, TypeError, AutorlError):
        pass
    log(f"K sweep (Appendix C): K ∈ {list(cfg.ks)}")
    try:
        result = sweep_k(ds, cfg, cache_dir=cache_dir, progress=False)
    except AutorlError as exc:
        log(f"K sweep failed: {exc}")
        return None, str(exc)
    atomic_write_text(path, json.dumps(_finite(result.to_dict()), indent=1) + "\n")
    return result, None


def _describe(run: RunResult) -> str:
    c = f"CVAE {run.cvae_steps} steps ({run.cvae_stop_reason}"
    c += ", reused)" if run.cvae_reused else f", {run.cvae_seconds:.0f} s)"
    return f"{run.name} seed {run.seed_index}: {c}, reward {run.reward_mean:.3f} ± {run.reward_std:.3f}"


def reproduce(
    spec: ReproduceSpec | str | os.PathLike[str],
    *,
    scale: str = "smoke",
    train_seeds: int = 1,
    workers: int = 1,
    out_root: str | os.PathLike[str] | None = None,
    log: Log | None = None,
    progress: bool = False,
    command: str | None = None,
) -> ReproduceResult:
    """Run (or resume) the five configurations of Section 4.3 and write the results table.

    Steps: D_full (collected once), D′ by Algorithm 1 (cached), the K sweep of Appendix C
    (cached), then every (configuration, training seed) run that has no up-to-date run file —
    in this process, or in ``workers`` spawned processes with one torch thread each — and
    finally ``results.{json,csv,md}`` in ``<output>/<task>-<scale>/``. Failed runs are
    reported (and retried by a rerun); the table is written from the runs that finished.

    Args:
        spec: a :class:`ReproduceSpec` or the path of its YAML.
        scale: ``smoke``, ``cpu`` or ``paper``.
        train_seeds: N independent policies and CVAEs per configuration (seed index s → seed
            ``spec.seed + s`` for both).
        workers: processes running (configuration, seed) jobs in parallel.
        out_root: results root overriding the spec's ``output``.
        log: receives one line per step and finished run (``None``: silent).
        progress: progress bars of data collection.
        command: the command line to record in the results.

    Returns:
        The :class:`ReproduceResult` (figures: :func:`autorl.report.write_paper_figures`).

    Raises:
        SpecError: bad spec, scale, ``train_seeds`` or ``workers``.
        AutorlError: data or distillation problems. A run's own error is not raised: it is
            listed in :attr:`ReproduceResult.failed_runs` (check it, or call
            :meth:`ReproduceResult.raise_for_failures`), and the table holds the runs that finished.

    Example:
        >>> result = reproduce("studies/reproduce-reach.yaml", scale="smoke")  # doctest: +SKIP
        >>> [c.name for c in result.configurations]  # doctest: +SKIP
        ['baseline', 'fixed', 'adaptive-3-5k', 'adaptive-6-10k', 'adaptive-10-15k']
    """
    from autorl.distill import distill_dataset

    t0 = time.perf_counter()
    say: Log = log or (lambda _m: None)
    if not isinstance(spec, ReproduceSpec):
        spec = load_reproduce_spec(spec)
    if isinstance(train_seeds, bool) or not isinstance(train_seeds, int) or train_seeds < 1:
        raise SpecError(f"train_seeds: must be an integer ≥ 1, got {train_seeds!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SpecError(f"workers: must be an integer ≥ 1, got {workers!r}")
    plan = plan_reproduction(spec, scale)
    root = Path(out_root) if out_root is not None else spec.path(spec.output)
    out_dir = root / f"{plan.task}-{scale}"
    out_dir.mkdir(parents=True, exist_ok=True)
    url = spec.storage_url
    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)

    path = _prepare_dataset(spec, scale, workers=workers, progress=progress, log=say)
    ds = _dataset(str(path))
    subset: DistillResult = distill_dataset(ds, plan.distill_config(), cache_dir=spec.cache_dir, progress=progress)
    say(
        f"D_full: {ds.n_episodes} episodes, {ds.n_transitions} transitions; D′ (α = {plan.alpha}, K = {plan.k}): "
        f"{subset.n_selected} episodes, {subset.dataset.n_transitions} transitions"
    )
    order = [c.name for c in plan.configurations]
    keys = {
        (name, s): run_key(plan, name, s, dataset_fingerprint=ds.fingerprint(), subset_key=subset.cache_key)
        for s in range(train_seeds)
        for name in order
    }
    done, todo = pending_runs(out_dir, keys)
    if done:
        say(f"resuming: {len(done)} of {len(keys)} runs already finished, {len(todo)} to go")
    jobs = [
        _Job(
            plan=plan,
            name=name,
            seed_index=s,
            run_key=keys[(name, s)],
            dataset_path=str(path),
            cache_dir=str(spec.cache_dir),
            storage_url=url,
            artifacts_dir=str(spec.artifacts_dir),
            out_dir=str(out_dir),
        )
        for name, s in todo
    ]
    finished: dict[tuple[str, int], RunResult] = dict(done)
    failures: list[str] = []
    sweep: KSweepResult | None = None
    sweep_error: str | None = None
    total = len(keys)

    def record(job: _Job, run: RunResult | None, exc: BaseException | None) -> None:
        if run is not None:
            finished[(job.name, job.seed_index)] = run
            say(f"[{len(finished)}/{total}] {_describe(run)}")
        else:
            failures.append(f"{job.name}-seed{job.seed_index}: {type(exc).__name__}: {exc}")
            say(f"FAILED {job.name} seed {job.seed_index}: {type(exc).__name__}: {exc}")

    if workers == 1 or len(jobs) <= 1:
        sweep, sweep_error = _k_sweep(plan, ds, out_dir=out_dir, cache_dir=spec.cache_dir, log=say)
        try:
            for job in jobs:
                try:
                    record(job, _execute(job), None)
                except Exception as exc:  # one run's failure must not lose the others (reported)
                    record(job, None, exc)
        finally:
            _close_evaluators()
    else:
        ctx = mp.get_context("spawn")  # a fresh interpreter: no inherited torch threads or DB handles
        with cf.ProcessPoolExecutor(
            max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_init_worker
        ) as pool:
            futures = {pool.submit(_execute, job): job for job in jobs}
            # the sweep runs here while the workers train (it is cached for reruns)
            sweep, sweep_error = _k_sweep(plan, ds, out_dir=out_dir, cache_dir=spec.cache_dir, log=say)
            for fut in cf.as_completed(futures):
                job = futures[fut]
                error = fut.exception()
                record(job, None if error is not None else fut.result(), error)

    runs = tuple(finished[k] for k in sorted(finished, key=lambda k: (order.index(k[0]), k[1])))
    result = ReproduceResult(
        plan=plan,
        train_seeds=train_seeds,
        configurations=summarize_runs(
            runs, order=order, conservative=plan.conservative, rng=np.random.default_rng(plan.seed)
        ),
        runs=runs,
        out_dir=out_dir,
        dataset={
            "path": str(path),
            "fingerprint": ds.fingerprint(),
            "episodes": ds.n_episodes,
            "transitions": ds.n_transitions,
            "behaviour_policy": ds.metadata.behaviour_policy,
            "behaviours": list(ds.metadata.behaviours),
        },
        distilled={
            "key": subset.cache_key,
            "episodes": subset.n_selected,
            "transitions": subset.dataset.n_transitions,
            "alpha": plan.alpha,
            "k": plan.k,
        },
        k_sweep=sweep,
        k_sweep_error=sweep_error,
        resumed_runs=len(done),
        new_runs=len(finished) - len(done),
        failed_runs=tuple(failures),
        seconds=time.perf_counter() - t0,
        command=command,
    )
    write_results(result)
    return result


def with_runs(result: ReproduceResult, runs: Sequence[RunResult]) -> ReproduceResult:
    """A copy of ``result`` whose table is recomputed from ``runs`` (tests, what-if tables)."""
    order = [c.name for c in result.plan.configurations]
    rows = summarize_runs(runs, order=order, conservative=result.plan.conservative, rng=np.random.default_rng(0))
    return replace(result, runs=tuple(runs), configurations=rows)
