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
* **only studies autorl drives with heartbeats** (:func:`mark_study`, the ``autorl_heartbeat``
  study user attr) are reaped: a study driven by plain Optuna may run trials without
  heartbeats, and those must be left alone.
"""

from __future__ import annotations

import copy
import warnings
import weakref
from typing import Any

import optuna
import sqlalchemy as sa
from optuna.trial import TrialState

from autorl._db import HeartbeatSettings, db_now, insert_ignore
from autorl._optuna_compat import heartbeat_trial_ids, rdb_engine, rdb_storage, study_storage, trial_id
from autorl.study._ledger import ensure_tables, orphan_watch

__all__ = ["HEARTBEAT_ATTR", "mark_study", "reap_orphans", "study_heartbeat"]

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
    beating = heartbeat_trial_ids(study) if running else set()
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
    due -= heartbeat_trial_ids(study)  # one that started beating since is alive after all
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
