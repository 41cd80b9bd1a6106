"""Running a study: checks first, the study created once, then N worker processes.

DESIGN.md §5: workers that create a study (or its tables) at the same moment on a fresh
database die, so the parent creates the study and the tables, then workers only
``load_study``. The total budget is counted over COMPLETE and PRUNED trials
(``MaxTrialsCallback``), so re-running a study resumes it: finished trials are kept and only
the remainder runs.

Before anything is written, the arguments, the dataset (when its file exists), the artifact
root and the storage are checked (:mod:`autorl.study._checks`), and a study that exists
already must have been created with the same spec and dataset (:mod:`autorl.study._identity`).
Every worker, local or remote, registers a number unique within the study that seeds its
sampler (:mod:`autorl.study._workers`). Heartbeats mark a killed worker's trial FAIL and re-queue it
(``RetryHeartbeatStaleTrialCallback``); a trial killed before its first heartbeat would stay
RUNNING forever, so :func:`reap_orphans` (:mod:`autorl.study._reaper`) fails and re-queues
such trials, by the database's clock, before each trial and around the study.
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
import sqlalchemy as sa
from optuna.trial import TrialState

from autorl._db import (
    create_engine,
    describe_error,
    retry_transient,
    set_connect_timeout,
    set_connections,
    set_pool_mode,
)
from autorl._optuna_compat import open_optuna_storage, open_proxy_storage
from autorl._redact import redact_text, redact_url
from autorl.data import OfflineDataset, save_dataset
from autorl.errors import AutorlError, RegistryError, SpecError
from autorl.run import ensure_dataset
from autorl.study._batched import TrialHeartbeats, optimize_batched
from autorl.study._checks import (
    check_artifacts,
    check_counts,
    check_dataset,
    check_storage,
    existing_dataset,
    sqlite_file,
)
from autorl.study._identity import (
    DATASET_ATTR,
    SPEC_HASH_ATTR,
    dataset_change,
    dataset_changed_message,
    record_identity,
    spec_change,
    spec_changed_message,
    spec_hash,
)
from autorl.study._ledger import Ledger, compute_report
from autorl.study._objective import Objective, SearchSpace, spent_trials
from autorl.study._optuna import build_pruner, build_sampler
from autorl.study._reaper import await_peers, mark_study, reap_orphans
from autorl.study._spec import StudySpec
from autorl.study._workers import register_worker
from autorl.study.outputs import (
    PolicyPruner,
    annotate_registry,
    annotate_study,
    failure_cause,
    no_complete_reason,
    removed_policies_line,
    summarize_tests,
    test_trials,
)

__all__ = ["StudySummary", "join_study", "prepare_dataset", "reap_orphans", "run_study", "summarize_study"]


def prepare_dataset(spec: StudySpec, *, progress: bool = True) -> OfflineDataset:
    """Load D_full from ``dataset.path``, collecting (or importing) it there first if it is missing;
    checked against the spec (:func:`~autorl.study.check_dataset`) before anything else is written."""
    dataset = ensure_dataset(spec.dataset_ref, progress=progress, extra={"study": spec.name})
    check_dataset(spec, dataset)
    return dataset


def _keep_conversion(spec: StudySpec, dataset: OfflineDataset) -> OfflineDataset:
    """Write the preflight's in-memory import to ``dataset.path`` (once every check has passed), so
    the objective loads it instead of converting the source again."""
    if spec.dataset.source is not None and not spec.dataset_path.exists():
        spec.dataset_path.parent.mkdir(parents=True, exist_ok=True)
        save_dataset(dataset, spec.dataset_path)
    return dataset


DATA_ATTR = "data"
"""Study user attr: the data's task family, whether Algorithm 1's success term applies, its source, the objective."""


def _data_attrs(spec: StudySpec, dataset: OfflineDataset) -> dict[str, Any]:
    return {
        "task": spec.task,
        "success_term": bool(dataset.has_success),
        "source": dataset.metadata.extra.get("source") or dataset.metadata.behaviour_policy,
        "objective": spec.objective.kind,
        "simulator": spec.evaluation.env,
    }


def _make_study(
    spec: StudySpec, study_name: str, storage: str | optuna.storages.BaseStorage, *, worker: int | None, create: bool
) -> optuna.Study:
    if isinstance(storage, str):
        storage = open_optuna_storage(storage, heartbeat=spec.storage.heartbeat)
    sampler = build_sampler(spec.sampler, seed=spec.seed, worker=worker, concurrent=spec.budget.batch > 1)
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


def _reap_quietly(study: optuna.Study, spec: StudySpec) -> None:
    """:func:`reap_orphans` between trials; a storage error there is reported, not fatal."""
    try:
        reap_orphans(study, spec.storage.grace_period, max_retry=spec.storage.max_retry)
    except (sa.exc.SQLAlchemyError, optuna.exceptions.StorageInternalError, RegistryError) as exc:
        print(f"worker: storage error while reaping orphans ({type(exc).__name__}); continuing", file=sys.stderr)


def _wait_for_storage(objective: Objective) -> None:
    """Before a trial is asked for: wait (backoff, up to ``AUTORL_DB_RETRY_SECONDS``) until the database
    hands this process a working connection, so that an unavailable database ("too many clients", a
    restart) costs one line per worker and no trial is created only to fail. SQLite has no such state
    (a lock is waited for by its busy timeout), and its engines are not the process's: nothing to do."""
    if sqlite_file(objective.storage_url) is not None:
        return
    engine = create_engine(objective.storage_url)

    def ping() -> None:
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))

    retry_transient("waiting for the database before asking for a trial", ping)


def _before_ask(study: optuna.Study, objective: Objective) -> None:
    _wait_for_storage(objective)
    _reap_quietly(study, objective.spec)


def _optimize(
    study: optuna.Study,
    objective: Objective,
    *,
    n_trials: int,
    timeout: float | None,
    direct: optuna.Study | None = None,
) -> None:
    """Run trials until the study holds ``n_trials`` COMPLETE+PRUNED trials (or the timeout); then, before
    leaving, wait for other workers' doubtful trials and run the retries of the dead ones (:func:`await_peers`).

    With ``budget.batch`` > 1 the trials run K at a time (:func:`~autorl.study._batched.optimize_batched`).
    ``direct``: the study on the database itself when ``study`` goes through the gRPC storage proxy;
    the reaper, the heartbeats and the kept policies use it.
    """
    budget = objective.spec.budget
    on_db = direct if direct is not None else study
    if budget.batch > 1:
        optimize_batched(
            study,
            objective,
            n_trials=n_trials,
            batch=budget.batch,
            timeout=timeout,
            device=budget.device,
            precision=budget.precision,
            log=objective.log,
            before_ask=lambda: _before_ask(on_db, objective),
            direct=direct,
        )
        return
    callbacks: list[Any] = []
    keep = objective.spec.storage.keep
    if keep.keeps_any:
        callbacks.append(PolicyPruner(objective.registry.store, keep, log=objective.log, study=on_db))
    run: Callable[[optuna.Trial], float] = objective
    beats: TrialHeartbeats | None = None
    if on_db is not study:  # behind the proxy, which records no heartbeat: this worker does
        beats = TrialHeartbeats(on_db)

        def run(trial: optuna.Trial) -> float:
            assert beats is not None
            beats.add(trial)
            try:
                return objective(trial)
            finally:
                beats.remove(trial)

    deadline = None if timeout is None else time.monotonic() + timeout
    try:
        _single_loop(study, objective, run, callbacks, n_trials=n_trials, deadline=deadline, on_db=on_db)
    finally:
        if beats is not None:
            beats.close()


def _single_loop(
    study: optuna.Study,
    objective: Objective,
    run: Callable[[optuna.Trial], float],
    callbacks: list[Any],
    *,
    n_trials: int,
    deadline: float | None,
    on_db: optuna.Study,
) -> None:
    retries = 0  # trials allowed past n_trials: retries of killed ones, found once the budget was met
    while True:
        if deadline is not None and time.monotonic() >= deadline:
            break
        if spent_trials(study) >= n_trials + retries:
            queued = await_peers(on_db, max_retry=objective.spec.storage.max_retry, log=objective.log)
            if not queued:
                break
            retries = max(0, spent_trials(study) - n_trials) + queued  # run them: their trials never finished
        _before_ask(on_db, objective)
        try:
            study.optimize(
                run,
                n_trials=1,
                callbacks=callbacks,
                catch=(Exception,),  # a trial's error fails that trial (its fail_reason), as in a batch
                gc_after_trial=True,
            )
        except (UnboundLocalError, AssertionError) as exc:  # Optuna issue #5280: storage errors in disguise
            cause = exc.__context__ or exc
            shown = redact_text(str(cause), [objective.storage_url])
            print(f"worker: storage error during a trial ({type(cause).__name__}: {shown}); retrying", file=sys.stderr)
            time.sleep(1.0)


def _worker_main(spec_json: str, study_name: str, storage_url: str, n_trials: int, vectorization: str = "sync") -> None:
    """One worker process: register a number in the study (its sampler's seed), then run trials."""
    from autorl._quiet import quiet

    quiet()  # a forkserver/spawn worker re-imports d3rlpy and gymnasium-robotics: keep their notices off
    import torch

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    spec = StudySpec.model_validate_json(spec_json)
    torch.set_num_threads(spec.budget.torch_threads())  # the parent resolved them for its workers
    set_connect_timeout(spec.storage.connect_timeout)
    set_connections(spec.storage.connections)
    proxy = spec.storage.proxy
    if proxy is not None:
        set_pool_mode("short-lived")  # Optuna's calls go through the proxy; ours are rare: none held at rest
    worker: int | str = "?"
    try:
        worker = register_worker(storage_url, study_name)
        direct = _make_study(spec, study_name, storage_url, worker=worker, create=False)
        study = direct
        if proxy is not None:
            study = _make_study(spec, study_name, open_proxy_storage(proxy), worker=worker, create=False)
        objective = Objective(
            spec,
            storage_url=storage_url,
            log=lambda m: print(f"[w{worker}] {m}", flush=True),
            vectorization="sync" if vectorization == "sync" else "auto",
        )
        try:
            _optimize(study, objective, n_trials=n_trials, timeout=spec.budget.timeout, direct=direct)
        finally:
            objective.close()
    except (AutorlError, sa.exc.SQLAlchemyError) as exc:  # one line per worker, not a traceback
        shown = str(exc) if isinstance(exc, AutorlError) else f"storage: {describe_error(exc)}"
        print(f"worker {worker}: error: {redact_text(shown, [storage_url])}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None


def _existing_study(storage: optuna.storages.BaseStorage, name: str) -> optuna.Study | None:
    try:
        return optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        return None


@dataclass(frozen=True, kw_only=True)
class _Prestart:
    """What the pre-start step found: the storage, the study if it exists, and how the spec and the
    dataset compare with the ones it was created with."""

    storage: optuna.storages.BaseStorage
    existing: optuna.Study | None
    attrs: dict[str, Any]
    diff: Any
    fingerprint: str
    data_attrs: dict[str, Any]
    data_change: Any


def _prestart(
    spec: StudySpec,
    url: str,
    name: str,
    *,
    n_trials: int | None,
    workers: int | None,
    join: bool,
    allow_spec_change: bool,
    progress: bool,
) -> _Prestart:
    """Everything that can reject the input, before anything is written: ``run_study`` and ``join_study``
    share it. The arguments, the sampler and pruner, the dataset (when its file exists), the artifact
    root, the storage (one connection, within the connect timeout); then the study (``join``: it must
    exist) and a spec or dataset that differs from its own (refused unless ``allow_spec_change``);
    the dataset is collected (or converted) last, once nothing else can fail."""
    check_counts(n_trials=n_trials, workers=workers)
    set_connect_timeout(spec.storage.connect_timeout)
    set_connections(spec.storage.connections)
    build_sampler(spec.sampler, seed=spec.seed)
    build_pruner(spec.pruner)
    dataset = existing_dataset(spec)
    check_artifacts(spec.artifacts_dir)
    missing = f"no study {name!r} in {redact_url(url)}; start it with `autorl optimize` first"
    db_file = sqlite_file(url)
    if join and db_file is not None and not db_file.is_file():  # opening it would create an empty database
        raise AutorlError(missing)
    if join and spec.storage.proxy is not None:
        set_pool_mode("short-lived")  # this process is a worker behind the proxy
    if spec.storage.proxy is not None:
        open_proxy_storage(spec.storage.proxy).close()  # answers within the connect timeout, or one line
    check_storage(url)
    optuna_storage = open_optuna_storage(url, heartbeat=spec.storage.heartbeat)
    existing = _existing_study(optuna_storage, name)
    if join and existing is None:
        raise AutorlError(missing)
    attrs: dict[str, Any] = dict(existing.user_attrs) if existing is not None else {}
    diff = spec_change(attrs, spec) if existing is not None else None
    if diff and not allow_spec_change:
        raise SpecError(spec_changed_message(diff))
    full = _keep_conversion(spec, dataset) if dataset is not None else prepare_dataset(spec, progress=progress)
    fingerprint, data_attrs = full.fingerprint(), _data_attrs(spec, full)
    del dataset, full  # the objective loads its own copy
    data_change = dataset_change(attrs, fingerprint)
    if data_change and not allow_spec_change:
        raise SpecError(dataset_changed_message(data_change, str(spec.dataset_path)))
    return _Prestart(
        storage=optuna_storage,
        existing=existing,
        attrs=attrs,
        diff=diff,
        fingerprint=fingerprint,
        data_attrs=data_attrs,
        data_change=data_change,
    )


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
    allow_spec_change: bool = False,
) -> optuna.Study:
    """Create (or resume) the spec's study and run it to ``n_trials`` COMPLETE+PRUNED trials.

    Args:
        spec: the validated study spec.
        n_trials: total trials (default: the budget's); already finished ones count.
        workers: local worker processes sharing the storage (1: run in this process; at most
            :data:`~autorl.study._checks.MAX_WORKERS`).
        storage: overrides the spec's storage URL.
        study_name: overrides the spec's name.
        search_space: a ``search_space(trial) -> dict`` replacing the spec's policy space
            (in-process only: ``workers`` must be 1).
        log: where per-trial progress lines go.
        progress: show progress bars for dataset collection.
        allow_spec_change: resume a study created with another spec or dataset (the change is
            recorded in its ``spec_changes`` user attr) instead of refusing.

    Raises:
        AutorlError: bad arguments, dataset, artifact root or storage (checked before anything
            is written), or a spec/dataset that differs from the study's (one line, with the diff).
    """
    if search_space is not None and workers != 1:
        raise SpecError("workers: a Python search_space callable runs in-process only; use workers=1")
    if spec.budget.reproducible and workers != 1:
        raise SpecError(f"budget.reproducible: a reproducible study runs one worker; drop --workers {workers}")
    url = storage or spec.storage_url
    name = study_name or spec.name
    pre = _prestart(
        spec, url, name, n_trials=n_trials, workers=workers, join=False, allow_spec_change=allow_spec_change,
        progress=progress,
    )  # fmt: skip
    total = int(n_trials if n_trials is not None else spec.budget.resolved("n_trials"))
    study = _make_study(spec, name, pre.storage, worker=None, create=True)
    Ledger(url).dispose()  # our tables exist before any worker starts
    record_identity(
        study,
        spec,
        pre.fingerprint,
        diff=pre.diff,
        data_change=pre.data_change,
        previous_hash=pre.attrs.get(SPEC_HASH_ATTR),
    )
    study.set_user_attr(DATA_ATTR, pre.data_attrs)
    mark_study(study, spec.storage.heartbeat)
    reap_orphans(study, spec.storage.grace_period, max_retry=spec.storage.max_retry)
    if workers == 1:
        study.sampler = build_sampler(
            spec.sampler, seed=spec.seed, worker=register_worker(url, name), concurrent=spec.budget.batch > 1
        )
        objective = Objective(spec, search_space=search_space, storage_url=url, log=log)
        loop = study
        if spec.storage.proxy is not None:
            loop = _make_study(spec, name, open_proxy_storage(spec.storage.proxy), worker=None, create=False)
            loop.sampler = study.sampler
        try:
            _optimize(loop, objective, n_trials=total, timeout=spec.budget.timeout, direct=study)
        finally:
            objective.close()
    else:
        ctx: Any = mp.get_context("spawn" if os.name == "nt" else "forkserver")
        per_worker = spec.with_compute(threads=spec.budget.torch_threads(workers))  # the cores shared out
        procs = [
            ctx.Process(target=_worker_main, args=(per_worker.model_dump_json(), name, url, total), daemon=False)
            for _ in range(workers)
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
    reap_orphans(study, spec.storage.grace_period, max_retry=spec.storage.max_retry)
    totals = compute_report(url, name).totals
    study.set_user_attr("compute", totals)
    finish_study(study, spec, storage_url=url, log=log)
    return study


def finish_study(
    study: optuna.Study, spec: StudySpec, *, storage_url: str, log: Callable[[str], None] | None = None
) -> None:
    """What a finished study leaves behind (DESIGN.md §8): the top trials tested on held-out
    seeds, then the dashboard notes of the study and of the CVAE registry."""
    say = log or (lambda _m: None)
    ev = spec.evaluation
    nothing = no_complete_reason(study)
    if nothing is not None and ev.test_top_k > 0:
        say(f"{nothing}: held-out tests skipped (nothing to test)")
    elif ev.test_top_k > 0 and spec.storage.keep.keeps_any:
        say(f"testing the top {ev.test_top_k} trials on held-out seeds {ev.test_seeds[0]}…{ev.test_seeds[-1]}")
        test_trials(
            study,
            spec,
            top_k=ev.test_top_k,
            seeds=ev.test_seeds,
            n_episodes=ev.test_episodes,
            artifact_store=spec.artifacts_dir,
        )
    removed = removed_policies_line(study)
    if removed is not None:
        say(removed)
    annotate_study(study, storage_url=storage_url, top_k=max(ev.test_top_k, 1))
    annotate_registry(storage_url, spec.artifacts_dir)


def join_study(
    spec: StudySpec,
    *,
    storage: str,
    study_name: str | None = None,
    n_trials: int | None = None,
    allow_spec_change: bool = False,
) -> None:
    """``autorl worker``: join an existing study from another machine and run trials until done.

    The same checks as :func:`run_study` come first; the study must exist (``autorl optimize``
    creates it) and have been created with the same spec and dataset unless
    ``allow_spec_change``.
    """
    name = study_name or spec.name
    pre = _prestart(
        spec, storage, name, n_trials=n_trials, workers=None, join=True, allow_spec_change=allow_spec_change,
        progress=False,
    )  # fmt: skip
    assert pre.existing is not None
    study, attrs, diff, fingerprint, data_change = pre.existing, pre.attrs, pre.diff, pre.fingerprint, pre.data_change
    if attrs.get(SPEC_HASH_ATTR) != spec_hash(spec) or attrs.get(DATASET_ATTR) != fingerprint:  # adopted or allowed
        record_identity(
            study, spec, fingerprint, diff=diff, data_change=data_change, previous_hash=attrs.get(SPEC_HASH_ATTR)
        )
    total = int(n_trials if n_trials is not None else spec.budget.resolved("n_trials"))
    _worker_main(spec.model_dump_json(), name, storage, total, vectorization="auto")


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
    tests: dict[str, Any] | None = None
    """Tuning vs held-out test score of the top trials (:func:`~autorl.study.summarize_tests`)."""
    data: dict[str, Any] | None = None
    """The study's data attrs: objective, whether the success term applies, the source."""
    no_complete: str | None = None
    """Why the study has no COMPLETE trial (:func:`~autorl.study.no_complete_reason`); None when it has one."""
    failure: str | None = None
    """The error most FAIL trials ended with (their ``fail_reason``); None when none failed by an error."""
    best_seeds: dict[str, Any] | None = None
    """A study of several training seeds per trial: the best trial's per-seed values, their spread and
    95% interval, and how they were aggregated (None for one seed per trial)."""

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def summarize_study(study: optuna.Study, storage_url: str) -> StudySummary:
    trials = study.get_trials(deepcopy=False)
    by = {s: sum(1 for t in trials if t.state == s) for s in TrialState}
    best_seeds = None
    try:
        best = study.best_trial
        best_value, best_params = best.value, dict(best.params)
        if isinstance(best.user_attrs.get("seed_values"), list):
            a = best.user_attrs
            best_seeds = {
                k: a.get(k)
                for k in (
                    "seeds",
                    "seed_values",
                    "seed_aggregate",
                    "seed_value_std",
                    "seed_value_ci95",
                    "seed_failures",
                )
            }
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
        tests=summarize_tests(study).to_dict(),
        data=study.user_attrs.get(DATA_ATTR),
        no_complete=no_complete_reason(study),
        failure=failure_cause([t for t in trials if t.state == TrialState.FAIL]),
        best_seeds=best_seeds,
    )
