"""The reproduction plan: the five configurations at one scale as a fixed grid of runs (pure).

:func:`plan_reproduction` resolves a :class:`~autorl.reproduce.ReproduceSpec` at a scale into a
:class:`ReproducePlan`: T, the baseline's warm-up, the scaled W and K (Section 4.3, Appendix
A.3). :meth:`ReproducePlan.run_spec` turns one (configuration, training seed) of the grid into
the :class:`~autorl.run.RunSpec` the run layer executes. No I/O.

The plan keeps its settings as plain dicts in the layout results files have always had, so
``results.json`` and the run keys (what a resume compares) do not change with the code.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal

from autorl.distill import DistillConfig, KSweepConfig
from autorl.errors import SpecError
from autorl.latent import CVAEConfig
from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig
from autorl.reproduce._spec import (
    BASELINE,
    FIXED,
    ReproduceSpec,
    adaptive_name,
    scaled_window,
    window_factor,
    window_label,
)
from autorl.run import DatasetRef, RunSpec

__all__ = ["ConfigurationPlan", "Kind", "ReproducePlan", "plan_reproduction"]

Kind = Literal["coupled", "fixed", "adaptive"]


def _scaled_k(k: int, scale: float) -> int:
    return max(2, round(k * scale))


def _changed(config: Any, names: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The fields of ``config`` (or only ``names``) that differ from the class defaults."""
    out: dict[str, Any] = {}
    for f in fields(config):
        if names is not None and f.name not in names:
            continue
        default = f.default_factory() if callable(f.default_factory) else f.default  # type: ignore[misc]
        value = getattr(config, f.name)
        if value != default:
            out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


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
    """The factor W_paper was multiplied by (the number, or T / 1M for ``proportional``)."""
    window_rule: str
    """The spec's setting as a label: ``proportional`` or ``w<factor>`` (e.g. ``w0.1``)."""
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
        return EvaluationConfig(**self.evaluation)

    def policy_config(self) -> PolicyConfig:
        return PolicyConfig(**self.policy)

    def distill_config(self) -> DistillConfig:
        return DistillConfig(**self.distill)

    def k_sweep_config(self) -> KSweepConfig | None:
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
        return CoupledCVAEConfig(warmup_fraction=self.warmup_fraction, **self._network())

    def _network(self) -> dict[str, Any]:
        net = {**self.cvae, "hidden_units": tuple(self.cvae["hidden_units"])}
        return net

    def cvae_config(self, name: str, s: int) -> CVAEConfig:
        """The decoupled CVAE of configuration ``name`` and training seed index ``s``."""
        c = self.configuration(name)
        if c.kind == "coupled":
            raise ValueError("the baseline's CVAE trains inside PLAS (coupled_config)")
        common: dict[str, Any] = {
            **self._network(),
            "batch_size": self.policy_config().batch_size,  # the coupled CVAE's batches are PLAS's
            "seed": self.train_seed(s),
        }
        if c.kind == "fixed":
            return CVAEConfig(fixed_steps=c.cvae_fixed_steps, **common)
        assert c.delta is not None and c.window is not None and c.patience is not None
        return CVAEConfig(delta=c.delta, window=c.window, patience=c.patience, max_steps=c.cvae_max_steps, **common)

    def run_spec(self, name: str, s: int, *, dataset: DatasetRef) -> RunSpec:
        """The run of configuration ``name`` and training seed index ``s`` on D_full ``dataset``.

        The baseline trains stock coupled PLAS for T steps (its warm-up inside); every decoupled
        configuration trains its CVAE on D′ (from the registry) and the policy for T − warm-up.
        """
        conf = self.configuration(name)
        common: dict[str, Any] = {
            "dataset": dataset,
            "policy": self.policy_config(),
            "evaluation": self.evaluation_config(),
            "eval_every": self.eval_every,
            "seed": self.train_seed(s),
        }
        if conf.kind == "coupled":
            return RunSpec(distill=None, cvae=self.coupled_config(), steps=self.total_steps, **common)
        return RunSpec(distill=self.distill_config(), cvae=self.cvae_config(name, s), steps=self.policy_steps, **common)

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "configurations"}
        d["configurations"] = [c.to_dict() for c in self.configurations]
        return d


def plan_reproduction(spec: ReproduceSpec, scale: str, *, window_scale: float | str | None = None) -> ReproducePlan:
    """Resolve the five configurations of Section 4.3 at ``scale`` (no I/O).

    T = ``total_steps``; the baseline warms up for ``round(warmup_fraction · T)`` steps
    (d3rlpy's own rounding via :meth:`CoupledCVAEConfig.resolve_warmup`); ``fixed`` trains
    its CVAE for exactly that many; the adaptive settings use the scaled W, patience P and
    the cap ``cvae_max_steps`` (default: the warm-up). ``window_scale`` overrides the scale's
    own (a number in (0, 1] or ``proportional``).

    Raises:
        SpecError: the override gives a W too long to stop on a plateau before the cap.
    """
    s = spec.scale(scale)
    total = s.total_steps
    warmup = round(spec.warmup_fraction * total)
    cap = s.cvae_max_steps or warmup
    rule = s.window_scale if window_scale is None else window_scale
    factor = window_factor(rule, total)
    problem = spec.window_problem(factor, cap)
    if problem:
        raise SpecError(f"window_scale {rule}: {problem}")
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
                window=scaled_window(a.window, factor),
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
        **_changed(spec.distill, ("gamma", "chunk_size", "n_passes")),
    }
    sweep: dict[str, Any] | None = None
    if spec.k_sweep is not None:
        ks = sorted({_scaled_k(x, s.k_scale) for x in spec.k_sweep.ks})
        sweep = {
            "ks": ks,
            "distill": distill,
            "n_neighbors": spec.k_sweep.n_neighbors,
            "grid_size": spec.k_sweep.grid_size,
            "max_points": spec.k_sweep.max_points,
            "seed": spec.seed,
        }
    ev = s.eval
    return ReproducePlan(
        name=spec.name,
        task=spec.task,
        scale=scale,
        seed=spec.seed,
        total_steps=total,
        warmup_steps=warmup,
        policy_steps=total - warmup,
        warmup_fraction=spec.warmup_fraction,
        window_scale=factor,
        window_rule=window_label(rule),
        alpha=spec.alpha,
        k=k,
        eval_every=s.eval_every,
        evaluation={
            "n_seeds": ev.n_seeds,
            "n_episodes": ev.n_episodes,
            "seed": ev.seed,
            "vectorization": ev.vectorization,
            "n_envs": ev.n_envs,
            **_changed(ev, ("n_workers",)),
        },
        policy=_changed(spec.policy),
        cvae={
            "learning_rate": spec.cvae.learning_rate,
            "beta": spec.cvae.beta,
            "hidden_units": list(spec.cvae.hidden_units),
            **_changed(spec.cvae, ("activation",)),
        },
        distill=distill,
        k_sweep=sweep,
        configurations=tuple(confs),
        conservative=adaptive_name(spec.adaptive[0].delta, spec.adaptive[0].window),
    )
