"""The paper's five-configuration reproduction (Section 4.3, Section 5, Appendices A.3 and B).

This module owns ``autorl reproduce``'s driver: D_full, D′, the K sweep, then every
(configuration, training seed) run, in this process or in worker processes. The pieces it
composes are their own modules: the YAML schema (:mod:`._reproduce_spec`), the pure plan
(:mod:`._reproduce_plan`), run files and resume (:mod:`._reproduce_runs`) and the table maths
and files (:mod:`._reproduce_table`). It draws nothing (the figures live in
:mod:`autorl.report._paper`, which reads the :class:`ReproduceResult` this module returns).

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
import json
import math
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from autorl._fs import atomic_write_text
from autorl.errors import AutorlError, SpecError
from autorl.study._reproduce_plan import ConfigurationPlan, ReproducePlan, plan_reproduction
from autorl.study._reproduce_runs import RunResult, _finite, pending_runs, read_run, run_key, run_path, write_run
from autorl.study._reproduce_spec import (
    BASELINE,
    CONFIGURATION_NAMES,
    CONSERVATIVE,
    SCALES,
    ReproduceSpec,
    adaptive_name,
    load_reproduce_spec,
    parse_reproduce_spec,
    scaled_window,
)
from autorl.study._reproduce_table import (
    ConfigurationSummary,
    ReproduceResult,
    results_markdown,
    run_correlations,
    summarize_runs,
    write_results,
)

if TYPE_CHECKING:
    from autorl.data import OfflineDataset
    from autorl.distill import DistillResult, KSweepResult

# The driver's namespace keeps every name of the reproduction (the pieces live in
# _reproduce_spec, _reproduce_plan, _reproduce_runs and _reproduce_table).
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

_CURVE_POINTS = 400  # loss-curve points kept per run file (block means of the artifact's history)

Log = Callable[[str], None]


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
    from autorl.data import collect_to_file

    path = spec.dataset_path(scale)
    if path.exists():
        return path
    d = spec.scale(scale).dataset
    log(f"collecting {d.episodes} {d.behaviour} episodes of {spec.task} into {path}")
    collect_to_file(
        path,
        task=spec.task,
        behaviour=d.behaviour,
        n_episodes=d.episodes,
        seed=d.seed,
        workers=d.workers or workers,
        timesteps=d.timesteps,
        progress=progress,
        extra={"reproduce": f"{spec.name}-{scale}"},
    )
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
