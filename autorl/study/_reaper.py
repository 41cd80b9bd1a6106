"""The orphan reaper: RUNNING trials whose worker died before its first heartbeat.

Optuna's heartbeats (``fail_stale_trials`` + ``RetryHeartbeatStaleTrialCallback``) fail and
re-queue a trial whose heartbeat went stale, comparing the database's clock with the
database's clock. A trial whose worker died between creating it and its first heartbeat has
no heartbeat row, so Optuna never looks at it again: it stays RUNNING forever.
:func:`reap_orphans` handles those, by the same rules:

* **time is the database's**: a RUNNING trial without a heartbeat is recorded the first time
  a reaper sees it (``autorl_orphan_watch``, ``first_seen`` in the database's clock,
  :func:`autorl._db.db_now`), and failed only once it has been seen so for longer than the
  grace period. ``trial.datetime_start`` is never used: Optuna stores it as the starting
  worker's naive local time, so a worker in another time zone, or with a skewed clock, would
  make a live trial look hours old;
* **a heartbeating trial is never touched** (it is alive on some machine); a stale one is left
  to Optuna's ``fail_stale_trials``, which the reaper calls only when its own storage's grace
  period is at least the study's (a misconfigured process must not fail live trials);
* **retries respect ``max_retry``**: the re-queue is Optuna's own
  ``RetryHeartbeatStaleTrialCallback(max_retry)`` (same ``failed_trial``/``retry_history``
  system attrs as a heartbeat retry), plus the ``retried_from`` user attr;
* **races are expected**: a trial that finished meanwhile (``UpdateFinishedTrialError``) is
  skipped; of two reapers failing one trial, only the one whose update won re-queues it;
* **a worker whose budget is met waits for the doubtful** (:func:`await_peers`): a trial killed
  just before the last trials finish would otherwise go stale after every worker has left, and
  stay RUNNING with no one to fail and retry it. Before it leaves, a worker waits until each
  other RUNNING trial has either beaten since it was first seen (alive: at most one heartbeat
  interval) or been failed and re-queued, and then runs the retries;
* **only studies autorl drives with heartbeats** (:func:`mark_study`, the ``autorl_heartbeat``
  study user attr) are reaped: a study driven by plain Optuna may run trials without
  heartbeats, and those must be left alone.
"""

from __future__ import annotations

import copy
import time
import warnings
import weakref
from collections.abc import Callable
from typing import Any

import optuna
import sqlalchemy as sa
from optuna.trial import TrialState

from autorl._db import HeartbeatSettings, db_now, insert_ignore
from autorl._optuna_compat import rdb_engine, rdb_storage, study_storage, trial_heartbeats, trial_id
from autorl.study._ledger import ensure_tables, orphan_watch

__all__ = ["HEARTBEAT_ATTR", "await_peers", "mark_study", "reap_orphans", "study_heartbeat"]

HEARTBEAT_ATTR = "autorl_heartbeat"
"""Study user attr: the heartbeat settings autorl drives the study with (its reaper's licence)."""

_DEFAULT_MAX_RETRY = HeartbeatSettings().max_retry

_tables_ready: weakref.WeakSet[sa.Engine] = weakref.WeakSet()


def mark_study(study: optuna.Study, heartbeat: HeartbeatSettings) -> None:
    """Record that autorl drives ``study`` with heartbeats (so :func:`reap_orphans` may reap it)."""
    study.set_user_attr(
        HEARTBEAT_ATTR,
        {"interval": heartbeat.interval, "grace_period": heartbeat.grace_period, "max_retry": heartbeat.max_retry},
    )


def study_heartbeat(study: optuna.Study) -> dict[str, Any] | None:
    """The heartbeat settings :func:`mark_study` recorded, or None for a study autorl does not drive."""
    mark = study.user_attrs.get(HEARTBEAT_ATTR)
    return mark if isinstance(mark, dict) else None


def _fail_stale_if_safe(study: optuna.Study, rdb: optuna.storages.RDBStorage, mark: dict[str, Any]) -> None:
    """Optuna's ``fail_stale_trials``, when this storage is no quicker to call a heartbeat stale than the study."""
    interval = rdb.get_heartbeat_interval()
    if interval is None:
        return
    own_grace = rdb.grace_period if rdb.grace_period is not None else 2 * interval
    if own_grace < float(mark.get("grace_period", 0)):
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)


def reap_orphans(study: optuna.Study, grace_period: float, *, max_retry: int | None = None) -> list[int]:
    """FAIL and re-queue RUNNING trials seen without a heartbeat for over ``grace_period`` s (DB time).

    Args:
        study: a study on an RDB storage; one that autorl did not mark (:func:`mark_study`) is
            left alone.
        grace_period: seconds a trial must have been seen RUNNING without a heartbeat.
        max_retry: times a trial may be re-queued (default: the study's recorded setting).

    Returns:
        The numbers of the trials this call failed (each re-queued unless out of retries).
    """
    mark = study_heartbeat(study)
    if mark is None:
        return []
    try:
        rdb = rdb_storage(study)
    except TypeError:  # not an RDB storage (in-memory): no heartbeats, no orphans
        return []
    _fail_stale_if_safe(study, rdb, mark)
    engine = rdb_engine(study)
    if engine not in _tables_ready:
        ensure_tables(engine)
        _tables_ready.add(engine)
    name = study.study_name
    running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    beating = trial_heartbeats(study).keys() if running else set()
    candidates = {trial_id(t): t for t in running if trial_id(t) not in beating}
    watch = orphan_watch.c
    with engine.begin() as conn:  # forget trials that finished or started beating
        conn.execute(orphan_watch.delete().where(watch.study_name == name, watch.trial_id.not_in(list(candidates))))
    if not candidates:
        return []
    for tid, t in candidates.items():
        insert_ignore(
            engine,
            orphan_watch,
            {"trial_id": tid, "study_name": name, "trial_number": t.number, "first_seen": db_now(engine)},
        )
    with engine.connect() as conn:
        due = {
            int(row[0])
            for row in conn.execute(
                sa.select(watch.trial_id).where(
                    watch.study_name == name,
                    watch.trial_id.in_(list(candidates)),
                    watch.first_seen < db_now(engine) - float(grace_period),
                )
            )
        }
    if not due:
        return []
    due -= trial_heartbeats(study).keys()  # one that started beating since is alive after all
    retries = int(mark.get("max_retry", _DEFAULT_MAX_RETRY)) if max_retry is None else max_retry
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        requeue = optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=retries)
    storage = study_storage(study)
    reaped = []
    for tid in sorted(due):
        try:
            won = storage.set_trial_state_values(tid, TrialState.FAIL)
        except optuna.exceptions.UpdateFinishedTrialError:
            won = False  # it finished meanwhile, or another reaper failed it first
        with engine.begin() as conn:
            conn.execute(orphan_watch.delete().where(watch.trial_id == tid))
        if not won:
            continue
        failed = copy.deepcopy(storage.get_trial(tid))
        failed.user_attrs = {**failed.user_attrs, "retried_from": failed.number}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            requeue(study, failed)
        reaped.append(candidates[tid].number)
    return reaped


def retries_waiting(study: optuna.Study) -> int:
    """WAITING trials that re-queue a failed one (``RetryHeartbeatStaleTrialCallback``'s ``failed_trial``)."""
    waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    return sum(
        1 for t in waiting if optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number(t) is not None
    )


def await_peers(
    study: optuna.Study,
    *,
    max_retry: int | None = None,
    log: Callable[[str], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Before a worker whose budget is met leaves: wait until no other RUNNING trial may be a dead one.

    A RUNNING trial is *alive* once its heartbeat has advanced since this call first saw it (a live
    worker beats every ``interval`` s, so that takes at most one interval), and *settled* once it has
    finished or been failed and re-queued (Optuna's ``fail_stale_trials``; an orphan without a heartbeat by
    :func:`reap_orphans`, in a study autorl marked). The wait ends when every RUNNING trial is one or the
    other, and after ``grace_period + 2 × interval + 5`` s at the latest (a trial of another process that
    does not beat as the study says). The heartbeat settings are the study's (:func:`mark_study`), else
    this storage's; a storage without heartbeats has nothing to wait for.

    Returns:
        The re-queued retries now WAITING (:func:`retries_waiting`): the worker runs them before it leaves,
        even though its budget is met, because the trials they retry never finished.
    """
    try:
        rdb = rdb_storage(study)
    except TypeError:  # not an RDB storage: no heartbeats
        return 0
    mark = study_heartbeat(study)
    own_interval = rdb.get_heartbeat_interval()
    if mark is None and own_interval is None:
        return 0
    interval = float(mark["interval"] if mark is not None else own_interval)  # type: ignore[arg-type]
    grace = float(mark["grace_period"] if mark is not None else rdb.grace_period or 2 * interval)
    poll = max(0.5, min(5.0, interval / 2))
    limit = clock() + grace + 2 * interval + 5
    first: dict[int, Any] = {}  # trial id → its heartbeat when first seen (None: it had none)
    alive: set[int] = set()
    told = False
    while True:
        running = {trial_id(t): t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))}
        beats = trial_heartbeats(study) if running else {}
        for tid in running:
            first.setdefault(tid, beats.get(tid))
            if tid in beats and beats[tid] != first[tid]:
                alive.add(tid)
        # an orphan (no heartbeat row) is reaped only in a study autorl drives: elsewhere it is not ours to judge
        doubtful = sorted(n for tid, n in running.items() if tid not in alive and (mark is not None or tid in beats))
        if not doubtful:
            break
        if clock() >= limit:
            if log is not None:
                log(f"trials {doubtful} still RUNNING without a heartbeat that advances; leaving them")
            break
        if log is not None and not told:
            told = True
            log(f"budget met; waiting for trials {doubtful} to beat or go stale (grace period {grace:g}s)")
        if mark is not None:
            reap_orphans(study, grace, max_retry=max_retry)
        elif own_interval is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                optuna.storages.fail_stale_trials(study)
        sleep(poll)
    return retries_waiting(study)
