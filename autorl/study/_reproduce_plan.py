"""The reproduction plan: what each of the five configurations trains at one scale (pure).

:func:`plan_reproduction` resolves a :class:`~autorl.study._reproduce_spec.ReproduceSpec` at a
scale into a :class:`ReproducePlan`: T, the baseline's warm-up, the scaled W and K, and the
config objects every run builds (Section 4.3, Appendix A.3). No I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from autorl.study._reproduce_spec import BASELINE, FIXED, ReproduceSpec, adaptive_name, scaled_window

if TYPE_CHECKING:
    from autorl.distill import DistillConfig, KSweepConfig
    from autorl.latent import CVAEConfig
    from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig

__all__ = ["ConfigurationPlan", "Kind", "ReproducePlan", "plan_reproduction"]

Kind = Literal["coupled", "fixed", "adaptive"]


def _scaled_k(k: int, scale: float) -> int:
    return max(2, round(k * scale))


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
