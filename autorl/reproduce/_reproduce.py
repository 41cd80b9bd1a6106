"""The paper's five-configuration reproduction (Section 4.3, Section 5, Appendices A.3 and B).

This module owns ``autorl reproduce``'s driver: D_full, D′, the K sweep, then every
(configuration, training seed) of the grid, each executed by the run layer
(:func:`autorl.run.run`, the same code path a study trial takes), in this process or in worker
processes. The pieces it composes are their own modules: the YAML schema (:mod:`._spec`), the
pure plan that turns the grid into :class:`~autorl.run.RunSpec` s (:mod:`._plan`), run files
and resume (:mod:`._runs`) and the results (:mod:`._results`). It draws and renders nothing:
the tables and figures live in :mod:`autorl.report`, which reads the :class:`ReproduceResult`
this module returns.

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
below the paper's, W is multiplied by the scale's ``window_scale`` (rounded, at least 1): a
number (e.g. ``0.1``), or ``proportional`` for T / 1M, which keeps the paper's W / T. The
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
``<out>/<results>/runs/<name>-seed<s>.json`` (``<results>``: the spec's ``results``, by default
``<task>-<scale>``, with ``-<rule>`` appended when ``window_scale`` overrides the spec's) with a key over everything that determines
it; a rerun skips runs whose file has the current key. The reproduction spec is its own YAML
schema under a top-level ``reproduce:`` key (see :class:`ReproduceSpec`).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from autorl._fs import atomic_write_text
from autorl.errors import AutorlError, SpecError
from autorl.reproduce._plan import ReproducePlan, plan_reproduction
from autorl.reproduce._results import ReproduceResult, recon_tail_steps, summarize_runs, write_results_json
from autorl.reproduce._runs import RunResult, _finite, pending_runs, run_key, write_run
from autorl.reproduce._spec import ReproduceSpec, load_reproduce_spec, window_label
from autorl.run import DatasetCache, DatasetRef, ensure_dataset, run

if TYPE_CHECKING:
    from autorl.data import OfflineDataset
    from autorl.distill import DistillResult, KSweepResult

__all__ = ["reproduce", "with_runs"]

Log = Callable[[str], None]


@dataclass(frozen=True, kw_only=True)
class _Job:
    """Everything a worker process needs for one run (plain, picklable values)."""

    plan: ReproducePlan
    name: str
    seed_index: int
    run_key: str
    dataset: DatasetRef
    cache_dir: str
    storage_url: str
    artifacts_dir: str
    out_dir: str


_DATASETS = DatasetCache()
_EVALUATORS: dict[str, Any] = {}


def _init_worker() -> None:
    from autorl._quiet import quiet

    quiet()  # spawned workers re-import torch/d3rlpy/gymnasium-robotics: keep their notices off
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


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


def _execute(job: _Job) -> RunResult:
    """Run one (configuration, training seed) of the grid through the run layer; write its file."""
    from autorl.latent import CVAERegistry

    plan = job.plan
    spec = plan.run_spec(job.name, job.seed_index, dataset=job.dataset)
    consumer = f"reproduce/{plan.name}-{plan.scale}/{job.name}/seed{job.seed_index}"
    with CVAERegistry(job.storage_url, job.artifacts_dir) as registry:
        record = run(
            spec,
            registry=registry,
            evaluator=_evaluator(plan),
            consumer=consumer,
            datasets=_DATASETS,
            cache_dir=job.cache_dir,
        )
    result = RunResult.from_record(record, name=job.name, seed_index=job.seed_index, run_key=job.run_key)
    write_run(job.out_dir, result)
    return result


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


def results_dir_name(spec: ReproduceSpec, scale: str, *, window_scale: float | str | None = None) -> str:
    """The results directory of ``scale`` under the output root: the spec's ``results`` filled in,
    plus ``-<rule>`` when ``window_scale`` overrides the scale's own W rule with another one.

    Example:
        >>> spec = load_reproduce_spec("studies/reproduce-reach-ddpg.yaml")
        >>> results_dir_name(spec, "cpu"), results_dir_name(spec, "cpu", window_scale="proportional")
        ('FetchReachDense-cpu-ddpg', 'FetchReachDense-cpu-ddpg-proportional')
        >>> results_dir_name(spec, "cpu", window_scale=0.1)
        'FetchReachDense-cpu-ddpg'
    """
    name = spec.results_name(scale)
    own = window_label(spec.scale(scale).window_scale)
    if window_scale is not None and window_label(window_scale) != own:
        name += f"-{window_label(window_scale)}"
    return name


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
    window_scale: float | str | None = None,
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
        window_scale: overrides the scale's ``window_scale`` (a number in (0, 1] or
            ``proportional``); the results directory gets ``-<rule>`` appended (``-proportional``,
            ``-w0.2``) unless it equals the spec's own setting.

    Returns:
        The :class:`ReproduceResult`.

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
    plan = plan_reproduction(spec, scale, window_scale=window_scale)
    root = Path(out_root) if out_root is not None else spec.path(spec.output)
    out_dir = root / results_dir_name(spec, scale, window_scale=window_scale)
    out_dir.mkdir(parents=True, exist_ok=True)
    url = spec.storage_url
    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)

    ref = spec.dataset_ref(scale)
    collecting = not Path(ref.path).exists() and ref.collect is not None
    if collecting:
        c = ref.collect
        assert c is not None
        say(f"collecting {c.episodes} {c.behaviour} episodes of {spec.task} into {ref.path}")
    t_stage = time.perf_counter()
    ensure_dataset(ref, workers=workers, progress=progress, extra={"reproduce": f"{spec.name}-{scale}"})
    path = Path(ref.path)
    ds = _DATASETS.get(ref)
    stages: dict[str, Any] = {"dataset_seconds": time.perf_counter() - t_stage, "dataset_collected": collecting}
    t_stage = time.perf_counter()
    subset: DistillResult = distill_dataset(ds, plan.distill_config(), cache_dir=spec.cache_dir, progress=progress)
    stages |= {"distill_seconds": time.perf_counter() - t_stage, "distill_cached": subset.from_cache}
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
            dataset=ref,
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

    def k_sweep() -> tuple[KSweepResult | None, str | None]:
        t = time.perf_counter()
        out = _k_sweep(plan, ds, out_dir=out_dir, cache_dir=spec.cache_dir, log=say)
        stages["k_sweep_seconds"] = time.perf_counter() - t
        return out

    if workers == 1 or len(jobs) <= 1:
        sweep, sweep_error = k_sweep()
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
            sweep, sweep_error = k_sweep()
            for fut in cf.as_completed(futures):
                job = futures[fut]
                error = fut.exception()
                record(job, None if error is not None else fut.result(), error)

    runs = tuple(finished[k] for k in sorted(finished, key=lambda k: (order.index(k[0]), k[1])))
    result = ReproduceResult(
        plan=plan,
        train_seeds=train_seeds,
        configurations=summarize_runs(
            runs,
            order=order,
            conservative=plan.conservative,
            rng=np.random.default_rng(plan.seed),
            recon_tail_steps=recon_tail_steps(plan),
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
        stage_seconds=stages,
        command=command,
    )
    write_results_json(result)
    return result


def with_runs(result: ReproduceResult, runs: Sequence[RunResult]) -> ReproduceResult:
    """A copy of ``result`` whose table is recomputed from ``runs`` (tests, what-if tables)."""
    order = [c.name for c in result.plan.configurations]
    rows = summarize_runs(
        runs,
        order=order,
        conservative=result.plan.conservative,
        rng=np.random.default_rng(0),
        recon_tail_steps=recon_tail_steps(result.plan),
    )
    return replace(result, runs=tuple(runs), configurations=rows)
