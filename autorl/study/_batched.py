"""Batched trials: one worker trains up to K trials at once, driven by Optuna's ask-and-tell.

DESIGN.md §7. The single-trial loop (``study.optimize`` with :class:`~autorl.study.Objective`)
trains one trial at a time; with ``budget.batch: K`` (or ``--batch K``) a worker instead

1. asks up to K trials (``study.ask``; the first round all K at once, their distinct latent
   spaces trained side by side, see below), suggests each one's parameters with the same
   :meth:`Objective.suggest` and builds its :class:`~autorl.run.RunSpec` with
   :meth:`Objective.run_spec`, gets its CVAE from the registry exactly as a single run does
   (:func:`~autorl.run.prepare_cvae`, recorded as the trial's use), and places it in a slot of a
   :class:`~autorl.run.BatchedRunner`;
2. trains all of them to the next evaluation boundary in one vectorised update per step and
   evaluates them together; each member's result is reported with the trial's
   :class:`~autorl.study.TrialReporter` (``trial.report`` + ``trial.should_prune``);
3. tells Optuna each finished trial (COMPLETE with its value; PRUNED when pruned or on a NaN
   loss; FAIL on an error), with the same user attrs and ledger row as a single trial
   (:meth:`Objective.account`), and refills the freed slots with newly asked trials at that
   boundary (continuous batching), until the budget (COMPLETE + PRUNED trials) is spent.

**The first trial trains alone.** Until the worker has finished its first trial, the batch holds
that one member; then it fills to K. All K members of a batch advance together, so a batch of K
started at once would deliver its first value only after all K have trained (the first minutes of a
study with nothing to look at); on a CPU an update's cost grows about linearly with K, so the one
member trains about K times faster and costs the study seconds. The rule counts trials, not time:
a seeded study stays reproducible.

**The first round trains its latent spaces side by side.** The first K trials are asked at once
(on any number of cores, so the same trials are asked); with two or more cores and threads, one
trial per distinct latent space among them has its CVAE trained at once, the first trial's here and
the others in child processes (:func:`_side_by_side`); the rest find theirs in the registry when
placed. The first trial starts training alone as soon as its own CVAE is ready, beside the children
still training theirs (on the cores they leave it), and the trials that need a child's CVAE wait for
it when the batch fills: the order of asks, placements and tells is the one a single core gives.

**Seed replicates** (``budget.seeds_per_trial: S``): a trial is S members that differ only in their
training seed (:meth:`Objective.member_specs`), placed together on S slots with the trial's one CVAE;
members only collect their evaluations, and after each advance the trial reports them aggregated,
is pruned as a whole (:meth:`~autorl.run.BatchedRunner.stop` on its other members) and is told once
its last member has finished (:meth:`Objective.account_members`). Slots are refilled by whole trials.

A trial whose architecture or batch size differs from the running batch waits (still RUNNING,
heartbeating) until the batch drains, then starts the next batch. Every live trial of the
worker heartbeats from one thread, so a killed worker's K trials go stale together and are
failed and retried by ``fail_stale_trials`` (called before every ask) like single trials.

Samplers: ask-and-tell asks K trials before any is told, so TPE is built with
``constant_liar=True`` (pending trials count as bad results, so the K asks spread out) unless
the spec sets it; GP/CMA-ES/random/QMC samplers are used as given (random and QMC are
independent per trial; CMA-ES and GP see the K pending trials as missing and may cluster them).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing as mp
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import optuna
from optuna.trial import TrialState

from autorl._optuna_compat import study_storage, trial_id
from autorl.policy import EvaluationResult, PrecisionChoice, usable_cores
from autorl.run import BatchedRunner, CVAEUse, RunRecord, RunSpec, prepare_cvae
from autorl.study._objective import Objective, TrialReporter, fail_reason, spent_trials
from autorl.study._reaper import await_peers
from autorl.study.outputs import FAIL_REASON_ATTR, PolicyPruner

__all__ = ["TrialHeartbeats", "optimize_batched"]

_T = TypeVar("_T")
_Build = Callable[[], tuple[CVAEUse, float]]
"""A trial's CVAE and distillation seconds, built already (or its error, re-raised)."""


@dataclass(eq=False)
class _Asked:
    """A trial in the batch: its ``budget.seeds_per_trial`` members (one run per training seed)."""

    trial: optuna.Trial
    specs: tuple[RunSpec, ...]
    cvae: CVAEUse
    distill_seconds: float
    reporter: TrialReporter
    slots: dict[int, int] = field(default_factory=dict)
    """Live members: slot → member index."""
    results: dict[int, tuple[int, EvaluationResult]] = field(default_factory=dict)
    """Member index → its evaluation of this boundary, reported (aggregated) once the batch has advanced."""
    records: dict[int, RunRecord] = field(default_factory=dict)
    """Member index → its finished run."""

    @property
    def spec(self) -> RunSpec:
        return self.specs[0]

    def collector(self, member: int) -> Callable[[int, EvaluationResult], bool]:
        def on_eval(step: int, result: EvaluationResult) -> bool:
            self.results[member] = (step, result)
            return False  # the trial's prune decision is taken on all its seeds, after the batch advanced

        return on_eval


class TrialHeartbeats:
    """One thread recording a heartbeat for every live trial of this worker (Optuna's, batched; and
    behind the gRPC storage proxy, which records none: ``study`` is then the worker's direct study)."""

    def __init__(self, study: optuna.Study) -> None:
        self._storage = study_storage(study)
        interval = getattr(self._storage, "get_heartbeat_interval", lambda: None)()
        self._interval = float(interval) if interval else None
        self._ids: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if self._interval is not None:
            self._thread = threading.Thread(target=self._loop, name="autorl-heartbeats", daemon=True)
            self._thread.start()

    def add(self, trial: optuna.Trial) -> None:
        tid = trial_id(trial)
        with self._lock:
            self._ids.add(tid)
        self._beat([tid])

    def remove(self, trial: optuna.Trial) -> None:
        with self._lock:
            self._ids.discard(trial_id(trial))

    def _beat(self, ids: list[int]) -> None:
        if self._interval is None:
            return
        for tid in ids:
            with contextlib.suppress(Exception):  # a missed beat is retried next interval
                self._storage.record_heartbeat(tid)  # type: ignore[attr-defined]

    def _loop(self) -> None:
        assert self._interval is not None
        while not self._stop.wait(self._interval):
            with self._lock:
                ids = sorted(self._ids)
            self._beat(ids)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def optimize_batched(
    study: optuna.Study,
    objective: Objective,
    *,
    n_trials: int,
    batch: int,
    timeout: float | None = None,
    device: str = "cpu",
    precision: PrecisionChoice = "fp32",
    log: Callable[[str], None] | None = None,
    before_ask: Callable[[], None] | None = None,
    direct: optuna.Study | None = None,
) -> None:
    """Run trials K at a time until the study holds ``n_trials`` COMPLETE + PRUNED trials, then wait for
    other workers' doubtful trials and run the retries of the dead ones (:func:`~autorl.study._reaper.await_peers`).

    Args:
        study: the study (its sampler should be built for concurrent asks, see the module doc).
        objective: supplies the search space, the run of a trial, the registry, the ledger.
        n_trials: total COMPLETE + PRUNED trials wanted (finished ones count: resumable).
        batch: K, trials trained at once.
        timeout: seconds after which no new trial is asked (live ones finish).
        device: torch device of the batch.
        precision: ``auto``, ``fp32`` or ``bf16`` (:func:`~autorl.policy.resolve_precision`).
        log: per-trial progress lines.
        before_ask: called before each ask (the runner reaps orphaned trials there).
        direct: the same study on the database itself when ``study`` goes through the gRPC storage
            proxy: heartbeats, stale trials and kept policies use it (the proxy records no heartbeat
            and caches finished trials).
    """
    import torch

    torch.set_num_threads(objective.threads)  # budget.threads: this worker's share of the cores
    say = log or (lambda _m: None)
    spec = objective.spec
    datasets = objective.datasets
    ref = spec.dataset_ref
    dataset, fingerprint = datasets.get(ref), datasets.fingerprint(ref)
    evaluator = objective.make_evaluator(members=batch)
    runner = BatchedRunner(
        dataset, fingerprint=fingerprint, slots=batch, evaluator=evaluator, device=device, precision=precision
    )
    say(
        f"batched training: K = {batch} trials at once, {runner.precision} on {device}"
        f"{'' if device != 'cpu' else f' ({torch.get_num_threads()} threads)'}"
        + ("; the first trial trains alone, so that its value comes early" if batch > 1 else "")
    )
    on_db = direct if direct is not None else study
    beats = TrialHeartbeats(on_db)
    keep = spec.storage.keep
    pruner = PolicyPruner(objective.registry.store, keep, log=say) if keep.keeps_any else None
    live: dict[int, _Asked] = {}  # slot → its trial (a trial of S seeds holds S slots)
    waiting: list[_Asked] = []
    seeds = spec.budget.seeds_per_trial
    told = 0  # trials this worker has finished: until the first is, it trains alone (a first value early)
    deadline = None if timeout is None else time.monotonic() + timeout

    ready: list[tuple[optuna.Trial, RunSpec, _Build | None]] = []  # the first round: asked, not placed yet
    beside = _Beside(threads=objective.threads)  # the first round's children, training CVAEs beside trial 0

    retries = 0  # trials allowed past n_trials: retries of killed ones, found once the budget was met

    def past_deadline() -> bool:
        return deadline is not None and time.monotonic() >= deadline

    def budget_left(extra: int = 0) -> bool:
        if past_deadline():
            return False
        running = len(set(map(id, live.values())))
        return spent_trials(study) + running + len(waiting) + len(ready) + extra < n_trials + retries

    def ask_trial() -> tuple[optuna.Trial, RunSpec] | None:
        if before_ask is not None:
            before_ask()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(on_db)
            # "Heartbeat of storage is supposed to be used with Study.optimize": TrialHeartbeats beats for us
            warnings.filterwarnings("ignore", message="Heartbeat of storage", category=UserWarning)
            trial = study.ask()
        beats.add(trial)
        try:
            latent, config = objective.suggest(trial)
            return trial, objective.run_spec(latent, config)
        except Exception as exc:  # a bad suggestion fails this trial only
            _fail(study, beats, trial, exc, url=objective.storage_url, log=say)
            return None

    def cvae_of(trial: optuna.Trial, run_spec: RunSpec) -> tuple[CVAEUse, float]:
        return prepare_cvae(
            run_spec,
            dataset=dataset,
            registry=objective.registry,
            consumer=objective.consumer(trial),
            cache_dir=spec.cache_dir,
            log=lambda m: say(f"trial {trial.number}: {m}"),
        )

    def prepared(trial: optuna.Trial, run_spec: RunSpec, built: _Build | None = None) -> _Asked | None:
        try:
            cvae, distill_seconds = (built or (lambda: cvae_of(trial, run_spec)))()
        except Exception as exc:  # a CVAE that cannot be built fails this trial only
            _fail(study, beats, trial, exc, url=objective.storage_url, log=say)
            return None
        objective.record_cvae(trial, cvae)
        specs = objective.member_specs(trial, run_spec)
        return _Asked(trial, specs, cvae, distill_seconds, objective.reporter(trial, run_spec))

    def ask() -> _Asked | None:
        asked = ask_trial()
        return None if asked is None else prepared(*asked)

    def first_round() -> list[tuple[optuna.Trial, RunSpec, _Build | None]]:
        """The first K trials, asked at once (on any number of cores, so that the same trials are
        asked), and with two or more cores their distinct latent spaces trained side by side; the
        others' CVAEs are prepared when they are placed."""
        asked: list[tuple[optuna.Trial, RunSpec]] = []
        while len(asked) < batch // seeds and budget_left(len(asked)):
            item = ask_trial()
            if item is not None:
                asked.append(item)
        if usable_cores() < 2 or objective.threads < 2:
            return [(t, r, None) for t, r in asked]
        registry = objective.registry
        saved, registry.num_threads = registry.num_threads, None  # _side_by_side sets them
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        pool = concurrent.futures.ProcessPoolExecutor(max_workers=max(1, usable_cores() - 1), mp_context=ctx)
        beside.pool = pool

        def child(trial: optuna.Trial, run_spec: RunSpec) -> Callable[[], tuple[CVAEUse, float]]:
            job = pool.submit(
                _child_cvae, spec.model_dump_json(), objective.storage_url, objective.consumer(trial), run_spec
            )
            beside.jobs.append(job)

            def get() -> tuple[CVAEUse, float]:
                cvae, seconds = job.result()
                key = (cvae.key or "")[:10]
                say(
                    f"trial {trial.number}: cvae {key} trained beside another ({cvae.steps} steps, {cvae.seconds:.1f}s)"
                )
                return cvae, seconds

            return get

        try:  # interrupted: the worker's finally closes the children
            builds = _side_by_side(asked, cvae_of, cores=usable_cores(), threads=objective.threads, child=child)
        finally:
            registry.num_threads = saved
        if len(builds) > 1:  # children still train: the first trial takes the cores they leave
            torch.set_num_threads(max(1, objective.threads - (len(builds) - 1)))
        beside.release_if_done()
        return [(t, r, builds.get(t.number)) for t, r in asked]

    def fits(item: _Asked) -> bool:  # a trial's seeds start together: it needs S free slots
        return runner.free_slots() >= len(item.specs) and runner.fits(item.spec, item.cvae)

    def place(item: _Asked) -> None:
        for j, member in enumerate(item.specs):  # the distillation was the trial's, paid once
            slot = runner.add(
                member, item.cvae, distill_seconds=item.distill_seconds if j == 0 else 0.0, on_eval=item.collector(j)
            )
            item.slots[slot] = j
            live[slot] = item

    def settle(before: dict[int, _Asked], done: list[tuple[int, RunRecord]]) -> list[_Asked]:
        """After an advance (``before``: the slots live when it started): record who finished, report each
        trial's seeds aggregated and prune all of a pruned trial's seeds at once, in the order the trials
        were placed (the runner evaluates in that order, so one-seed trials report as they always have); returns
        the trials whose every member has finished."""
        for slot, record in done:
            item = live.pop(slot)
            item.records[item.slots.pop(slot)] = record
        finished: list[_Asked] = []
        for item in dict.fromkeys(before.values()):
            if item.results:
                steps = {step for step, _ in item.results.values()}
                assert len(steps) == 1, f"trial {item.trial.number}: its seeds evaluated at different steps {steps}"
                results = [item.results[j][1] for j in sorted(item.results)]
                item.results.clear()
                if item.reporter.report_members(steps.pop(), results):
                    for slot in sorted(item.slots):  # pruned: every seed of the trial stops now
                        item.records[item.slots.pop(slot)] = runner.stop(slot)
                        live.pop(slot)
            if not item.slots:
                finished.append(item)
        return finished

    try:
        while True:
            if not live and waiting:  # the last batch drained: the waiting trials start the next one
                while waiting and fits(waiting[0]):
                    place(waiting.pop(0))
            if batch > 1 and not told and not (live or waiting or ready):
                ready = first_round()
            while ready and not waiting and runner.free_slots() >= seeds and (told or not live):
                item = prepared(*ready.pop(0))  # a child's CVAE: waits for it here
                if item is None:
                    continue
                if fits(item):
                    place(item)
                else:
                    waiting.append(item)
            while not (waiting or ready) and runner.free_slots() >= seeds and (told or not live) and budget_left():
                item = ask()
                if item is None:
                    continue
                if fits(item):
                    place(item)
                else:
                    waiting.append(item)  # another architecture: it starts once this batch drains
            if not live:
                if waiting or ready:
                    continue
                if past_deadline():
                    break
                queued = await_peers(on_db, max_retry=spec.storage.max_retry, log=say)
                if not queued:
                    break
                retries = max(0, spent_trials(study) - n_trials) + queued  # run them: their trials never finished
                continue
            beside.release_if_done()  # every child has finished: the worker's threads are its own again
            before = dict(live)
            for item in settle(before, runner.advance()):
                told += 1
                records = [item.records[j] for j in range(len(item.specs))]
                try:
                    value = objective.account_members(item.trial, records, pruned_at=item.reporter.pruned_at)
                except optuna.TrialPruned as exc:
                    _tell(study, beats, item.trial, state=TrialState.PRUNED, why=str(exc), log=say)
                except Exception as exc:
                    _fail(study, beats, item.trial, exc, url=objective.storage_url, log=say)
                else:
                    _tell(study, beats, item.trial, value=value, log=say)
                if pruner is not None:
                    pruner(on_db, item.trial)  # type: ignore[arg-type]
    finally:
        running = list(dict.fromkeys(i.trial for i in live.values()))
        unfinished = [*running, *(i.trial for i in waiting), *(t for t, _, _ in ready)]
        for trial in unfinished:  # interrupted: like study.optimize, fail what was running
            with contextlib.suppress(Exception):
                _tell(study, beats, trial, state=TrialState.FAIL, why="worker stopped", log=say)
        beside.close()
        beats.close()
        evaluator.close()


def _side_by_side(
    asked: list[tuple[optuna.Trial, RunSpec]],
    build: Callable[[optuna.Trial, RunSpec], tuple[CVAEUse, float]],
    *,
    cores: int,
    threads: int,
    child: Callable[[optuna.Trial, RunSpec], Callable[[], tuple[CVAEUse, float]]],
) -> dict[int, Callable[[], tuple[CVAEUse, float]]]:
    """Train the distinct latent spaces of ``asked`` side by side: one here, the others in child processes.

    Trials with equal distillation and CVAE settings share a latent key, so one trial per such
    group is built; the others then find the key in the registry. The first group is built in
    this process on one torch thread (a CVAE's update is too small to gain from a second intra-op
    thread: measured none on 2 cores), up to ``cores − 1`` others each in a child process of one
    thread (``child`` starts one and returns its result's getter). Processes, not threads: d3rlpy
    draws the CVAE's noise from torch's global generator, which two threads would share, so a CVAE
    trained beside another would differ from one trained alone; a child has its own and gives the
    same artifact (tested). Returns, per trial number built, a callable giving its result (re-raising
    its error): this process's is built before the return, a child's is waited for on the first call
    (when its trial is placed), so that the first trial trains while the children still train.
    """
    groups: dict[str, tuple[optuna.Trial, RunSpec]] = {}
    for trial, run_spec in asked:
        groups.setdefault(repr((run_spec.distill, run_spec.cvae)), (trial, run_spec))
    firsts = list(groups.values())[: max(1, cores)]
    if len(firsts) < 2 or threads < 2:
        return {}
    import torch

    getters = {t.number: child(t, r) for t, r in firsts[1:]}  # started first: they import while we train
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        here = firsts[0]
        out = {here[0].number: _settled(lambda: build(*here))}
    finally:
        torch.set_num_threads(saved)
    out.update({n: _once(get) for n, get in getters.items()})  # the children's: waited for when placed
    return out


@dataclass
class _Beside:
    """The first round's child processes (CVAEs training beside the first trial) and the worker's threads."""

    pool: concurrent.futures.ProcessPoolExecutor | None = None
    threads: int = 1
    """The worker's torch threads, given back once the children are done."""
    jobs: list[concurrent.futures.Future[tuple[CVAEUse, float]]] = field(default_factory=list)

    def release_if_done(self) -> None:
        """Give the worker its threads back as soon as every child has finished (before its result is used)."""
        if self.pool is not None and all(job.done() for job in self.jobs):
            self.close()

    def close(self) -> None:
        """Wait for (or, interrupted, cancel what has not started of) the children; restore the threads."""
        if self.pool is None:
            return
        pool, self.pool = self.pool, None
        pool.shutdown(wait=True, cancel_futures=True)
        import torch

        torch.set_num_threads(self.threads)


def _once(fn: Callable[[], _T]) -> Callable[[], _T]:
    """``fn`` run on the first call only; later calls return its value, or raise its error, again."""
    done: list[Callable[[], _T]] = []

    def get() -> _T:
        if not done:
            done.append(_settled(fn))
        return done[0]()

    return get


def _settled(fn: Callable[[], _T]) -> Callable[[], _T]:
    """Run ``fn`` now; a callable that returns its value, or raises its error, later."""
    try:
        value = fn()
    except Exception as exc:
        error = exc

        def fail() -> _T:
            raise error

        return fail
    return lambda: value


def _child_cvae(spec_json: str, storage_url: str, consumer: str, run_spec: RunSpec) -> tuple[CVAEUse, float]:
    """In a child process: one trial's CVAE, as :func:`~autorl.run.prepare_cvae` gives it (one thread)."""
    from autorl._quiet import quiet

    quiet()
    import torch

    torch.set_num_threads(1)
    from autorl._db import set_connect_timeout, set_connections
    from autorl.study._spec import StudySpec

    spec = StudySpec.model_validate_json(spec_json)
    set_connect_timeout(spec.storage.connect_timeout)
    set_connections(spec.storage.connections)
    objective = Objective(spec, storage_url=storage_url, threads=1)
    try:
        dataset = objective.datasets.get(spec.dataset_ref)
        return prepare_cvae(
            run_spec, dataset=dataset, registry=objective.registry, consumer=consumer, cache_dir=spec.cache_dir
        )
    finally:
        objective.close()


def _fail(
    study: optuna.Study,
    beats: TrialHeartbeats,
    trial: optuna.Trial,
    exc: BaseException,
    *,
    url: str,
    log: Callable[[str], None],
) -> None:
    """Tell ``trial`` FAIL for an error of its own, recording its ``fail_reason`` (the budget counts it)."""
    why = fail_reason(exc, storage_url=url)
    with contextlib.suppress(Exception):  # the reason is for people; the FAIL must be told regardless
        trial.set_user_attr(FAIL_REASON_ATTR, why)
    _tell(study, beats, trial, state=TrialState.FAIL, why=why, log=log)


def _tell(
    study: optuna.Study,
    beats: TrialHeartbeats,
    trial: optuna.Trial,
    *,
    value: float | None = None,
    state: TrialState | None = None,
    why: str = "",
    log: Callable[[str], None],
) -> None:
    beats.remove(trial)
    if state is None:
        study.tell(trial, value)
        log(f"trial {trial.number}: finished with value {value:.4f}")
    else:
        study.tell(trial, state=state)
        log(f"trial {trial.number}: {state.name.lower()}{f' ({why})' if why else ''}")
