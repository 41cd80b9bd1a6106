"""The results: per-configuration statistics (pure) and ``results.json``.

:func:`summarize_runs` turns finished runs into one :class:`ConfigurationSummary` per
configuration (Section 5: change and std change vs the baseline, speed-ups vs the conservative
setting, Appendix B; IQM, bootstrap CI and a test beyond the paper; the maths is
:mod:`autorl.stats`'s); :class:`ReproduceResult` holds a reproduction and builds the
``results.json`` document, which :func:`write_results_json` writes. Its CSV and Markdown
renderings are the report stage's (:func:`autorl.report.write_results_tables`).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from autorl._fs import atomic_write_text
from autorl.errors import AutorlError
from autorl.reproduce._plan import ReproducePlan
from autorl.reproduce._runs import RunResult, _finite
from autorl.reproduce._spec import BASELINE, CONSERVATIVE
from autorl.stats import (
    bootstrap_ci,
    iqm,
    mann_whitney,
    percent_change,
    spearman,
    t_interval,
    welch_detectable_difference,
    welch_t,
)

if TYPE_CHECKING:
    from autorl.distill import KSweepResult

__all__ = [
    "MANN_WHITNEY_SCOPE",
    "RESULTS_SCHEMA",
    "WELCH_SCOPE",
    "ConfigurationSummary",
    "ReproduceResult",
    "run_correlations",
    "summarize_runs",
    "write_results_json",
]

RESULTS_SCHEMA = 1
"""Version of ``results.json``'s layout."""
MANN_WHITNEY_SCOPE = (
    "evaluation variability only: one trained policy per configuration (N = 1), the test compares "
    "its per-eval-seed mean rewards with the baseline's; it says nothing about training variability"
)
WELCH_SCOPE = "training variability: per-training-seed mean rewards (N independent policies and CVAEs each)"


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
    """Mean over training seeds of the registry's final loss, averaged over each run's own last W
    updates (for ``fixed``: the config's default W), so not comparable across configurations; use
    :attr:`recon_tail_loss`. None for the coupled baseline: d3rlpy does not report it."""
    recon_tail_loss: float | None = None
    """Mean over training seeds of the reconstruction loss over the same last ``recon_tail_steps``
    updates of every decoupled run (:meth:`RunResult.recon_tail`): the comparable "final loss"."""
    iqm: float
    """Interquartile mean of the pooled per-eval-seed means (rliable)."""
    ci95: tuple[float, float]
    """95 % stratified bootstrap CI of the mean: each training seed is a stratum of eval-seed means."""
    ci95_train: tuple[float, float] | None
    """95 % t-interval over the per-training-seed means (None at N = 1)."""
    test: dict[str, Any] | None
    """``{name, statistic, p_value, n, scope, detectable_difference, detectable_difference_pct}``
    against the baseline (None for the baseline). ``detectable_difference``: the smallest true
    difference of means Welch's test would detect at 80 % power and α = 0.05, from the two arms'
    observed spreads of per-training-seed means (:func:`~autorl.stats.welch_detectable_difference`;
    None at N = 1); ``_pct``: as a percentage of the baseline's |mean|."""
    policy_seconds: float = 0.0
    """Mean policy-training wall seconds of a run (for the baseline, after its coupled warm-up: that is its CVAE seconds)."""
    eval_seconds: float = 0.0
    """Mean evaluation wall seconds of a run."""
    wall_seconds: float = 0.0
    """Mean wall seconds of a whole run (CVAE from the registry or trained, policy, evaluation)."""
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
            detectable = welch_detectable_difference(
                float(np.std(a, ddof=1)), float(np.std(b, ddof=1)), len(a), len(b), alpha=0.05, power=0.8
            )
        else:
            a = list(runs[0].per_seed)
            b = list(base[0].per_seed)
            res = mann_whitney(a, b)
            scope = MANN_WHITNEY_SCOPE
            detectable = None
    base_mean = float(np.mean(b))
    return {
        "name": res.test,
        "statistic": res.statistic,
        "p_value": res.p_value,
        "n": [len(a), len(b)],
        "scope": scope,
        # the smallest true difference from the baseline this design detects at 80 % power (α = 0.05)
        "detectable_difference": detectable,
        "detectable_difference_pct": None
        if detectable is None or base_mean == 0
        else 100.0 * detectable / abs(base_mean),
    }


def summarize_runs(
    runs: Sequence[RunResult],
    *,
    order: Sequence[str] | None = None,
    baseline: str = BASELINE,
    conservative: str | None = CONSERVATIVE,
    rng: np.random.Generator,
    n_resamples: int = 2000,
    recon_tail_steps: int | None = None,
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
        recon_tail_steps: the common tail of :attr:`ConfigurationSummary.recon_tail_loss`
            (:func:`recon_tail_steps`); ``None``: not computed.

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
        tails = [r.recon_tail(recon_tail_steps) for r in rs] if recon_tail_steps else []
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
                recon_tail_loss=float(np.mean([t for t in tails if t is not None]))
                if tails and all(t is not None for t in tails)
                else None,
                iqm=iqm(pooled),
                ci95=bootstrap_ci([list(r.per_seed) for r in rs], n_resamples=n_resamples, rng=rng),
                ci95_train=t_interval(means),
                test=None if name == baseline else _test(rs, base),
                policy_seconds=float(np.mean([r.policy_seconds for r in rs])),
                eval_seconds=float(np.mean([r.eval_seconds for r in rs])),
                wall_seconds=float(np.mean([r.wall_seconds for r in rs])),
                speedup_vs_conservative=cons_steps / steps if adaptive and cons_steps and steps > 0 else None,
                speedup_seconds_vs_conservative=cons_secs / secs if adaptive and cons_secs and secs > 0 else None,
            )
        )
    return tuple(rows)


def recon_tail_steps(plan: ReproducePlan) -> int:
    """The common tail of the comparable final loss: the shortest W of the plan's adaptive settings."""
    return min((c.window for c in plan.configurations if c.window), default=1)


def _recon(run: RunResult, tail: int | None) -> float | None:
    value = run.recon_tail(tail) if tail else run.final_recon_loss
    return value if value is not None and math.isfinite(value) else None


def run_correlations(runs: Sequence[RunResult], *, recon_tail_steps: int | None = None) -> dict[str, Any]:
    """Spearman correlations over the decoupled runs (one point per configuration × training seed).

    ``recon_vs_reward`` tests Section 5.2's claim that a lower reconstruction loss does not mean
    a better policy (a negative ρ means lower loss went with higher reward), on each run's loss
    over its last ``recon_tail_steps`` updates (the same tail for all; ``None``: the registry's
    final loss, whose tail is each run's own W); ``cvae_steps_vs_reward`` relates the reward to
    how long the CVAE trained.
    """
    dec = [r for r in runs if _recon(r, recon_tail_steps) is not None]
    out: dict[str, Any] = {"n_runs": len(dec), "recon_tail_steps": recon_tail_steps}
    pairs = {
        "recon_vs_reward": [float(_recon(r, recon_tail_steps) or 0.0) for r in dec],
        "cvae_steps_vs_reward": [float(r.cvae_steps) for r in dec],
    }
    rewards = [r.reward_mean for r in dec]
    for name, xs in pairs.items():
        if len(dec) < 3 or len(set(xs)) < 2 or len(set(rewards)) < 2:
            out[name] = None
            continue
        res = spearman(xs, rewards)
        out[name] = {"rho": res.rho, "p_value": res.p_value}
    return out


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
    stage_seconds: dict[str, Any] = field(default_factory=dict)
    """This call's wall seconds of the stages before the runs: ``dataset_seconds`` (collecting or
    loading D_full; ``dataset_collected``), ``distill_seconds`` (``distill_cached``) and
    ``k_sweep_seconds`` (beside the runs when ``workers`` > 1; cached on a rerun)."""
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
                "window_rule": plan.window_rule,
                "adaptive_cap": f"cvae_max_steps = {plan.configurations[-1].cvae_max_steps} "
                "(default: the baseline's warm-up; the paper states no cap)",
                "evaluation": plan.evaluation,
                "eval_every": plan.eval_every,
                "conservative": plan.conservative,
                "reward_statistic": "mean ± std over the per-eval-seed mean rewards (Appendix A.3), averaged "
                "over training seeds",
                "ci95": "stratified bootstrap of the mean (2000 resamples), each training seed a stratum of "
                "per-eval-seed means; ci95_train: t-interval over per-training-seed means (N ≥ 2)",
                "power": "detectable_difference: smallest true difference of means Welch's test detects at "
                "80 % power (α = 0.05) given both arms' observed std of per-training-seed means (N ≥ 2)",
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
            "correlations": run_correlations(self.runs, recon_tail_steps=recon_tail_steps(plan)),
            "k_sweep": None if self.k_sweep is None else self.k_sweep.to_dict(),
            "k_sweep_error": self.k_sweep_error,
            "seconds": self.seconds,
            "stage_seconds": self.stage_seconds,
        }
        return _finite(doc)  # type: ignore[no-any-return]


def write_results_json(result: ReproduceResult) -> Path:
    """Write ``results.json`` atomically into ``result.out_dir`` (the tables: :mod:`autorl.report`)."""
    path = result.out_dir / "results.json"
    atomic_write_text(path, json.dumps(result.to_dict(), indent=2, ensure_ascii=False) + "\n")
    return path
