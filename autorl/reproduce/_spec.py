"""The reproduction spec: YAML under ``reproduce:`` → a validated :class:`ReproduceSpec`.

This module owns the schema of ``studies/reproduce-<task>.yaml`` (one task, its budgets per
scale, the five configurations' settings) and the names of the configurations it defines
(Section 4.3). Its sections validate *into* the stages' own configs (``distill`` →
:class:`~autorl.distill.DistillConfig`, ``cvae`` → :class:`~autorl.latent.CVAENetworkConfig`,
``policy`` → :class:`~autorl.policy.PolicyConfig`, ``eval`` →
:class:`~autorl.policy.EvaluationConfig`, ``dataset.collect`` → :class:`~autorl.run.CollectConfig`,
each adaptive setting → the δ and W of a :class:`~autorl.latent.CVAEConfig`). Errors name the key
path, e.g. ``scales.smoke.total_steps: must be ≥ 2``. What a spec *means* at one scale is
:func:`~autorl.reproduce.plan_reproduction`'s job.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from autorl.data import resolve_task
from autorl.distill import DistillConfig, KSweepConfig
from autorl.errors import AutorlError, SpecError
from autorl.latent import CVAEConfig, CVAENetworkConfig
from autorl.policy import EvaluationConfig, PolicyConfig
from autorl.run import DatasetRef
from autorl.run._sections import ConfigSection, DatasetSpec, read_yaml, validate_model

__all__ = [
    "BASELINE",
    "CONFIGURATION_NAMES",
    "CONSERVATIVE",
    "FIXED",
    "PAPER_TOTAL_STEPS",
    "PROPORTIONAL",
    "SCALES",
    "ReproduceSpec",
    "ScaleSpec",
    "StorageSettings",
    "adaptive_name",
    "load_reproduce_spec",
    "parse_reproduce_spec",
    "parse_window_scale",
    "scaled_window",
    "window_factor",
    "window_label",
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
PAPER_TOTAL_STEPS = 1_000_000
"""T of the paper's protocol (Appendix A.3), the budget its W = 5k / 10k / 15k were chosen for."""
PROPORTIONAL = "proportional"
"""``window_scale: proportional``: W keeps the paper's W / T (W · T / 1M)."""


def adaptive_name(delta: float, window: int) -> str:
    """``adaptive-<δ in %>-<W in thousands>k``, from the paper's (unscaled) W.

    Example:
        >>> adaptive_name(0.06, 10_000), adaptive_name(0.1, 15_000), adaptive_name(0.025, 2_500)
        ('adaptive-6-10k', 'adaptive-10-15k', 'adaptive-2.5-2.5k')
    """
    return f"adaptive-{round(delta * 100, 6):g}-{window / 1000:g}k"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Adaptive = Annotated[CVAEConfig, ConfigSection(CVAEConfig, include=("delta", "window"))]
"""One adaptive setting (δ, W) at the paper's scale (Section 4.3, configuration 3): W is scaled
by ``window_scale`` below the paper's budget."""

Evaluation = Annotated[EvaluationConfig, ConfigSection(EvaluationConfig, defaults={"vectorization": "sync"})]
"""The evaluation protocol (Appendix A.3: 10 env seeds × 10 episodes); ``sync`` by default, since
the reproduction's worker processes already fill the cores."""


class ScaleSpec(_Model):
    """One budget: total steps, window scaling, data size, evaluation and K scaling."""

    total_steps: int = Field(ge=2)
    """T: the baseline's warm-up + policy steps; every configuration's policy gets T − warm-up."""
    window_scale: float | Literal["proportional"]
    """How W shrinks below the paper's budget: W used = max(1, round(W_paper · factor)), where the
    factor is this number (1.0 at the paper's budget) or, for ``proportional``, T / 1M, so that
    W / T stays the paper's (5k–15k of 1M: W = 100 / 200 / 300 at T = 20k)."""
    cvae_max_steps: int | None = Field(default=None, ge=1)
    """Cap of the adaptive CVAE runs; default the baseline's warm-up steps."""
    k_scale: float = Field(default=1.0, gt=0, le=1)
    """Algorithm 1's K and the K sweep's Ks are multiplied by this (rounded, at least 2)."""
    eval_every: int = Field(default=0, ge=0)
    """Periodic evaluations every this many policy steps (0: only the final one)."""
    eval: Evaluation = Field(default_factory=lambda: EvaluationConfig(vectorization="sync"))
    """:class:`~autorl.policy.EvaluationConfig` fields."""
    dataset: DatasetSpec
    """D_full: ``path`` (default ``studies/data/reproduce-<name>-<scale>.h5``) and ``collect``."""

    @field_validator("window_scale", mode="before")
    @classmethod
    def _window_scale(cls, v: Any) -> Any:
        if not _valid_window_scale(v):
            raise ValueError(f"must be a number in (0, 1] or {PROPORTIONAL!r}, got {v!r}")
        return v

    @property
    def window_factor(self) -> float:
        """The factor W_paper is multiplied by (:attr:`window_scale` resolved)."""
        return window_factor(self.window_scale, self.total_steps)


class StorageSettings(_Model):
    """Where the CVAE registry lives."""

    url: str = "sqlite:///studies/reproduce.db"
    """SQLAlchemy URL of the registry database."""
    artifacts: str = "studies/artifacts"
    """Artifact store root (CVAE payloads; the distillation cache goes under ``distill-cache``)."""


_PAPER_ADAPTIVE = (
    CVAEConfig(delta=0.03, window=5_000),
    CVAEConfig(delta=0.06, window=10_000),
    CVAEConfig(delta=0.10, window=15_000),
)


class ReproduceSpec(_Model):
    """A reproduction of Section 4.3 for one task, at the budgets of ``scales``.

    Example:
        >>> from autorl.reproduce import plan_reproduction
        >>> spec = parse_reproduce_spec({"reproduce": {
        ...     "name": "reach", "task": "FetchReachDense",
        ...     "scales": {"smoke": {"total_steps": 600, "window_scale": 0.004,
        ...                          "dataset": {"collect": {"episodes": 200}}}}}})
        >>> [c.name for c in plan_reproduction(spec, "smoke").configurations]
        ['baseline', 'fixed', 'adaptive-3-5k', 'adaptive-6-10k', 'adaptive-10-15k']
        >>> parse_reproduce_spec({"reproduce": {"name": "r", "task": "FetchReachDense",
        ...     "scales": {"smoke": {"total_steps": 1, "window_scale": 0.1, "dataset": {"collect": {"episodes": 2}}}}}})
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
    adaptive: tuple[Adaptive, ...] = _PAPER_ADAPTIVE
    """The adaptive settings (δ, W); the first is the conservative one speed-ups are measured against."""
    distill: Annotated[DistillConfig, ConfigSection(DistillConfig, exclude=("alpha", "seed"))] = Field(
        default_factory=DistillConfig
    )
    """Algorithm 1 (:class:`~autorl.distill.DistillConfig` fields but α and the seed, given above);
    ``k`` at the paper's scale, multiplied by each scale's ``k_scale``."""
    k_sweep: Annotated[KSweepConfig | None, ConfigSection(KSweepConfig, exclude=("distill", "seed"), nullable=True)] = (
        Field(default_factory=KSweepConfig)
    )
    """The K-sensitivity analysis of Appendix C (Figure 5; :class:`~autorl.distill.KSweepConfig`
    fields, Ks at the paper's scale); ``null`` skips it."""
    cvae: Annotated[CVAENetworkConfig, ConfigSection(CVAENetworkConfig)] = Field(default_factory=CVAENetworkConfig)
    """The CVAE shared by every configuration, coupled or not (d3rlpy's PLAS defaults, Appendix A.3)."""
    policy: Annotated[PolicyConfig, ConfigSection(PolicyConfig)] = Field(default_factory=PolicyConfig)
    """:class:`~autorl.policy.PolicyConfig` fields (default: d3rlpy's, as the paper)."""
    storage: StorageSettings = Field(default_factory=StorageSettings)
    output: str = "dashboards/results"
    """Results root; a run writes ``<output>/<results>/``."""
    results: str = Field(default="{task}-{scale}", pattern=r"^[A-Za-z0-9{}][A-Za-z0-9{}_.-]{0,99}$")
    """Name of the results directory under :attr:`output`; ``{task}`` and ``{scale}`` are filled in
    (e.g. ``{task}-{scale}-ddpg`` for a second data protocol beside the default one)."""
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

    @field_validator("results")
    @classmethod
    def _results(cls, v: str) -> str:
        try:
            v.format(task="t", scale="s")
        except (KeyError, IndexError, ValueError):
            raise ValueError("may use only the fields {task} and {scale}") from None
        return v

    @field_validator("adaptive")
    @classmethod
    def _adaptive(cls, v: tuple[CVAEConfig, ...]) -> tuple[CVAEConfig, ...]:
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
        for scale, s in self.scales.items():
            warmup = round(self.warmup_fraction * s.total_steps)
            if warmup < 1 or warmup >= s.total_steps:
                raise ValueError(f"scales.{scale}.total_steps: warm-up {warmup} must leave ≥ 1 policy step and be ≥ 1")
            problem = self.window_problem(s.window_factor, s.cvae_max_steps or warmup)
            if problem:
                raise ValueError(
                    f"scales.{scale}.window_scale: {problem}; lower window_scale or raise total_steps / cvae_max_steps"
                )
        return self

    def window_problem(self, factor: float, cap: int) -> str | None:
        """Why W scaled by ``factor`` cannot stop on a plateau before ``cap`` CVAE updates (None: it can)."""
        for a in self.adaptive:
            w = scaled_window(a.window, factor)
            if (self.patience + 1) * w > cap:
                return (
                    f"{adaptive_name(a.delta, a.window)} uses W = {w}, which needs ≥ (P + 1)·W = "
                    f"{(self.patience + 1) * w} CVAE steps to stop on a plateau, but the cap is {cap}"
                )
        return None

    # -- resolved paths ----------------------------------------------------------------------
    def path(self, p: str) -> Path:
        """``p`` resolved against :attr:`base_dir` (``~`` expanded)."""
        q = Path(os.path.expanduser(p))
        return q if q.is_absolute() else Path(self.base_dir) / q

    def results_name(self, scale: str) -> str:
        """The results directory's name at ``scale`` (:attr:`results` filled in)."""
        return self.results.format(task=self.task, scale=scale)

    def dataset_path(self, scale: str) -> Path:
        s = self.scale(scale)
        return self.path(s.dataset.path or f"studies/data/reproduce-{self.name}-{scale}.h5")

    def dataset_ref(self, scale: str) -> DatasetRef:
        """D_full of ``scale`` as the run layer takes it."""
        d = self.scale(scale).dataset
        return DatasetRef(
            path=str(self.dataset_path(scale)), task=self.task, collect=d.collect, fingerprint=d.fingerprint
        )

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


def _valid_window_scale(v: Any) -> bool:
    """``proportional`` or a number in (0, 1] (NaN and booleans are not)."""
    return v == PROPORTIONAL or (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v <= 1)


def window_factor(window_scale: float | str, total_steps: int) -> float:
    """The factor of a ``window_scale`` setting: the number itself, or T / 1M for ``proportional``.

    Example:
        >>> window_factor(0.1, 20_000), window_factor("proportional", 20_000)
        (0.1, 0.02)
        >>> scaled_window(5_000, window_factor("proportional", 20_000))
        100
    """
    if window_scale == PROPORTIONAL:
        return total_steps / PAPER_TOTAL_STEPS
    if not _valid_window_scale(window_scale):
        raise SpecError(f"window_scale: must be a number in (0, 1] or {PROPORTIONAL!r}, got {window_scale!r}")
    return float(window_scale)


def parse_window_scale(text: str) -> float | str:
    """``--window-scale`` of the CLI: ``proportional`` or a number in (0, 1].

    Raises:
        SpecError: anything else, in one line.
    """
    if text.strip().lower() == PROPORTIONAL:
        return PROPORTIONAL
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not _valid_window_scale(value):
        raise SpecError(f"--window-scale: must be a number in (0, 1] or {PROPORTIONAL!r}, got {text!r}")
    return value


def window_label(window_scale: float | str) -> str:
    """Short name of a window rule for directory names and tables: ``proportional`` or ``w0.1``."""
    return PROPORTIONAL if window_scale == PROPORTIONAL else f"w{float(window_scale):g}"


_MESSAGES: dict[str, Callable[[dict[str, Any]], str]] = {
    "greater_than_equal": lambda c: f"must be ≥ {c['ge']}",
    "greater_than": lambda c: f"must be > {c['gt']}",
    "less_than_equal": lambda c: f"must be ≤ {c['le']}",
    "less_than": lambda c: f"must be < {c['lt']}",
    "extra_forbidden": lambda c: "unknown key (remove it or check its spelling)",
    "missing": lambda c: "required",
}


def _hidden(part: str) -> bool:
    """pydantic's dict-key, validator and literal tags in error locations (not key path parts)."""
    return part == "[key]" or part.startswith(("function-", "literal["))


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
    return validate_model(ReproduceSpec, body, source=source, base_dir=base_dir, hidden=_hidden, messages=_MESSAGES)


def load_reproduce_spec(path: str | os.PathLike[str]) -> ReproduceSpec:
    """Read a reproduction spec (``studies/reproduce-<task>.yaml``); paths resolve against the cwd."""
    p, data = read_yaml(path, what="reproduction spec")
    return parse_reproduce_spec(data, source=str(p), base_dir=".")
