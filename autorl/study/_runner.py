"""Running a study: the dataset first, the study created once, then N worker processes.

DESIGN.md §5: workers that create a study (or its tables) at the same moment on a fresh
database die, so the parent creates the study and the tables, then workers only
``load_study``. The total budget is counted over COMPLETE and PRUNED trials
(``MaxTrialsCallback``), so re-running a study resumes it: finished trials are kept and only
the remainder runs. Heartbeats mark a killed worker's trial FAIL and re-queue it
(``RetryHeartbeatStaleTrialCallback``); a trial killed before its first heartbeat would stay
RUNNING forever, so :func:`reap_orphans` fails such trials once their grace period is over.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import optuna
from optuna.trial import TrialState

from autorl._db import open_optuna_storage
from autorl._optuna_compat import heartbeat_trial_ids, study_storage, trial_id
from autorl.data import OfflineDataset
from autorl.errors import AutorlError, SpecError
from autorl.run import ensure_dataset
from autorl.study._ledger import Ledger, compute_report
from autorl.study._objective import Objective, SearchSpace
from autorl.study._optuna import build_pruner, build_sampler
from autorl.study._spec import StudySpec

__all__ = ["StudySummary", "join_study", "prepare_dataset", "reap_orphans", "run_study", "summarize_study"]

_COUNTED = (TrialState.COMPLETE, TrialState.PRUNED)


def prepare_dataset(spec: StudySpec, *, progress: bool = True) -> OfflineDataset:
    """Load D_full from ``dataset.path``, collecting it there first if it is missing."""
    return ensure_dataset(spec.dataset_ref, progress=progress, extra={"study": spec.name})


def _counted(study: optuna.Study) -> int:
    return len(study.get_trials(deepcopy=False, states=_COUNTED))


def reap_orphans(study: optuna.Study, grace_period: float) -> list[int]:
    """FAIL RUNNING trials that never wrote a heartbeat and started over ``grace_period`` s ago."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)
    running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    if not running:
        return []
    beating = heartbeat_trial_ids(study)
    storage = study_storage(study)
    now = time.time()
    reaped = []
    for t in running:
        started = t.datetime_start.timestamp() if t.datetime_start else now
        if trial_id(t) not in beating and now - started > grace_period:
            storage.set_trial_state_values(trial_id(t), TrialState.FAIL)
            study.enqueue_trial(t.params, user_attrs={"retried_from": t.number})
            reaped.append(t.number)
    return reaped


def _make_study(spec: StudySpec, study_name: str, storage_url: str, *, worker: int, create: bool) -> optuna.Study:
    storage = open_optuna_storage(storage_url, heartbeat=spec.storage.heartbeat)
    sampler = build_sampler(spec.sampler, seed=spec.seed + worker)
    pruner = build_pruner(spec.pruner)
    if create:
        return optuna.create_study(
            study_name=study_name,
            storage=storage,
            sampler=sampler,
            pruner=pruner,
            direction="maximize",
            load_if_exists=True,
        )
    return optuna.load_study(study_name=study_name, storage=storage, sampler=sampler, pruner=pruner)


def _optimize(
    study: optuna.Study,
    objective: Objective,
    *,
    n_trials: int,
    timeout: float | None,
) -> None:
    """Run trials until the study holds ``n_trials`` COMPLETE+PRUNED trials (or the timeout)."""
    stop = optuna.study.MaxTrialsCallback(n_trials, states=_COUNTED)
    deadline = None if timeout is None else time.monotonic() + timeout
    while _counted(study) < n_trials:
        if deadline is not None and time.monotonic() >= deadline:
            break
        try:
            study.optimize(
                objective,
                n_trials=1,
                callbacks=[stop],
                catch=(),
                gc_after_trial=True,
            )
        except (UnboundLocalError, AssertionError) as exc:  # Optuna issue #5280: storage errors in disguise
            cause = exc.__context__ or exc
            print(f"worker: storage error during a trial ({type(cause).__name__}: {cause}); retrying", file=sys.stderr)
            time.sleep(1.0)


def _worker_main(
    spec_json: str, study_name: str, storage_url: str, n_trials: int, worker: int, vectorization: str = "sync"
) -> None:
    import torch

    torch.set_num_threads(1)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    spec = StudySpec.model_validate_json(spec_json)
    study = _make_study(spec, study_name, storage_url, worker=worker, create=False)
    objective = Objective(
        spec,
        storage_url=storage_url,
        log=lambda m: print(f"[w{worker}] {m}", flush=True),
        vectorization="sync" if vectorization == "sync" else "auto",
    )
    try:
        _optimize(study, objective, n_trials=n_trials, timeout=spec.budget.timeout)
    finally:
        objective.close()


def run_study(
    spec: StudySpec,
    *,
    n_trials: int | None = None,
    workers: int = 1,
    storage: str | None = None,
    study_name: str | None = None,
    search_space: SearchSpace | None = None,
    log: Callable[[str], None] | None = None,
    progress: bool = True,
) -> optuna.Study:
    """Create (or resume) the spec's study and run it to ``n_trials`` COMPLETE+PRUNED trials.

    Args:
        spec: the validated study spec.
        n_trials: total trials (default: the budget's); already finished ones count.
        workers: local worker processes sharing the storage (1: run in this process).
        storage: overrides the spec's storage URL.
        study_name: overrides the spec's name.
        search_space: a ``search_space(trial) -> dict`` replacing the spec's policy space
            (in-process only: ``workers`` must be 1).
        log: where per-trial progress lines go.
        progress: show progress bars for dataset collection.
    """
    if search_space is not None and workers != 1:
        raise SpecError("workers: a Python search_space callable runs in-process only; use workers=1")
    if workers < 1:
        raise SpecError(f"workers: must be ≥ 1, got {workers}")
    url = storage or spec.storage_url
    name = study_name or spec.name
    total = int(n_trials if n_trials is not None else spec.budget.resolved("n_trials"))
    # everything that can reject the spec runs before the database is touched
    build_sampler(spec.sampler, seed=spec.seed)
    build_pruner(spec.pruner)
    prepare_dataset(spec, progress=progress)
    study = _make_study(spec, name, url, worker=0, create=True)
    Ledger(url).dispose()  # our tables exist before any worker starts
    study.set_user_attr("spec", spec.model_dump(mode="json"))
    reap_orphans(study, spec.storage.grace_period)
    if workers == 1:
        objective = Objective(spec, search_space=search_space, storage_url=url, log=log)
        try:
            _optimize(study, objective, n_trials=total, timeout=spec.budget.timeout)
        finally:
            objective.close()
    else:
        ctx: Any = mp.get_context("spawn" if os.name == "nt" else "forkserver")
        procs = [
            ctx.Process(target=_worker_main, args=(spec.model_dump_json(), name, url, total, w), daemon=False)
            for w in range(workers)
        ]
        for p in procs:
            p.start()
        try:
            for p in procs:
                p.join()
        except KeyboardInterrupt:
            for p in procs:
                p.terminate()
            raise
        failed = [p.exitcode for p in procs if p.exitcode != 0]
        if failed:
            print(f"warning: {len(failed)} worker(s) exited with codes {failed}", file=sys.stderr)
    reap_orphans(study, spec.storage.grace_period)
    totals = compute_report(url, name).totals
    study.set_user_attr("compute", totals)
    return study


def join_study(spec: StudySpec, *, storage: str, study_name: str | None = None, n_trials: int | None = None) -> None:
    """``autorl worker``: join an existing study from another machine and run trials until done."""
    name = study_name or spec.name
    prepare_dataset(spec, progress=False)
    try:
        optuna.load_study(study_name=name, storage=open_optuna_storage(storage, heartbeat=spec.storage.heartbeat))
    except KeyError:
        raise AutorlError(f"no study {name!r} in {storage}; start it with `autorl optimize` first") from None
    total = int(n_trials if n_trials is not None else spec.budget.resolved("n_trials"))
    _worker_main(spec.model_dump_json(), name, storage, total, worker=os.getpid() % 1000, vectorization="auto")


@dataclass(frozen=True, kw_only=True)
class StudySummary:
    """What ``autorl optimize`` prints at the end."""

    study_name: str
    n_complete: int
    n_pruned: int
    n_failed: int
    n_running: int
    best_value: float | None
    best_params: dict[str, Any]
    compute: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def summarize_study(study: optuna.Study, storage_url: str) -> StudySummary:
    trials = study.get_trials(deepcopy=False)
    by = {s: sum(1 for t in trials if t.state == s) for s in TrialState}
    try:
        best = study.best_trial
        best_value, best_params = best.value, dict(best.params)
    except ValueError:
        best_value, best_params = None, {}
    return StudySummary(
        study_name=study.study_name,
        n_complete=by[TrialState.COMPLETE],
        n_pruned=by[TrialState.PRUNED],
        n_failed=by[TrialState.FAIL],
        n_running=by[TrialState.RUNNING],
        best_value=best_value,
        best_params=best_params,
        compute=compute_report(storage_url, study.study_name).totals,
    )
