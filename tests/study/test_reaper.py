"""The orphan reaper (autorl.study.reap_orphans): database time, heartbeats, max_retry, races, plain studies.

An orphan is a RUNNING trial whose worker died before its first heartbeat. These tests make
them by hand (``storage.create_new_trial``), in this process or in a subprocess that stands
for a worker on another machine (another time zone, a skewed clock).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest
import sqlalchemy as sa
from optuna.trial import TrialState

from autorl._db import HeartbeatSettings
from autorl._optuna_compat import open_optuna_storage, study_id, study_storage, trial_id
from autorl.study import reap_orphans
from autorl.study._reaper import await_peers, mark_study

DIST = optuna.distributions.FloatDistribution(0.0, 1.0)


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'reaper.db'}"


def _marked_study(url: str, name: str = "s", *, grace: int = 1, max_retry: int = 2) -> optuna.Study:
    """A study as ``autorl optimize`` leaves it: created with heartbeats and marked as ours."""
    settings = HeartbeatSettings(interval=1, grace_period=grace, max_retry=max_retry)
    study = optuna.create_study(
        study_name=name, storage=open_optuna_storage(url, heartbeat=settings), direction="maximize"
    )
    mark_study(study, settings)
    return study


def _orphan(study: optuna.Study, x: float = 0.5) -> int:
    """A RUNNING trial with a parameter and no heartbeat (its worker died right after creating it)."""
    storage = study_storage(study)
    tid = storage.create_new_trial(study_id(study))
    storage.set_trial_param(tid, "x", x, DIST)
    return tid


def test_an_orphan_is_reaped_after_it_was_seen_for_the_grace_period(url: str) -> None:
    study = _marked_study(url)
    _orphan(study)
    assert reap_orphans(study, grace_period=1.0) == []  # first seen now: too young to call dead
    time.sleep(1.3)
    assert reap_orphans(study, grace_period=60.0) == []  # seen for 1.3 s only
    assert reap_orphans(study, grace_period=1.0) == [0]
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.WAITING]
    retry = trials[1]
    assert retry.params == {"x": 0.5}  # the retry re-uses its parameters
    assert retry.user_attrs["retried_from"] == 0
    assert optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number(retry) == 0  # Optuna's own re-queue
    assert reap_orphans(study, grace_period=1.0) == []  # nothing left to reap
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        assert conn.execute(sa.text("SELECT count(*) FROM autorl_orphan_watch")).scalar_one() == 0
    engine.dispose()


def test_a_study_loaded_from_a_url_string(url: str) -> None:
    """Regression: ``optuna.load_study(storage=URL)`` wraps the RDBStorage in a _CachedStorage without
    ``.engine`` (``AttributeError`` in the reaper before it went through ``autorl._optuna_compat``)."""
    _orphan(_marked_study(url))
    loaded = optuna.load_study(study_name="s", storage=url)
    assert reap_orphans(loaded, grace_period=0.5) == []
    time.sleep(0.8)
    assert reap_orphans(loaded, grace_period=0.5) == [0]
    assert [t.state for t in loaded.get_trials()] == [TrialState.FAIL, TrialState.WAITING]


@pytest.mark.postgres
def test_a_study_loaded_from_a_bare_postgresql_url(postgres_url: str) -> None:
    bare = sa.make_url(postgres_url).set(drivername="postgresql").render_as_string(hide_password=False)
    _orphan(_marked_study(bare))
    loaded = optuna.load_study(study_name="s", storage=bare)
    assert reap_orphans(loaded, grace_period=0.5) == []
    time.sleep(0.8)
    assert reap_orphans(loaded, grace_period=0.5) == [0]
    assert [t.state for t in loaded.get_trials()] == [TrialState.FAIL, TrialState.WAITING]


@contextlib.contextmanager
def _local_timezone(tz: str) -> Iterator[None]:
    old = os.environ.get("TZ")
    os.environ["TZ"] = tz
    time.tzset()
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("TZ", None)
        else:
            os.environ["TZ"] = old
        time.tzset()


_START_A_TRIAL = textwrap.dedent(
    """
    import sys, time
    import optuna

    offset = float(sys.argv[3])
    if offset:
        real = time.time
        time.time = lambda: real() + offset  # a machine whose clock is off
    study = optuna.load_study(study_name=sys.argv[2], storage=sys.argv[1])
    trial = study.ask()  # RUNNING; Optuna stores datetime_start as this machine's naive local time
    trial.suggest_float("x", 0.0, 1.0)
    print(trial.number)
    """
)


@pytest.mark.parametrize(
    ("worker_tz", "worker_clock_offset", "reaper_tz", "reaper_clock_offset"),
    [
        ("UTC", 0.0, "Asia/Tokyo", 0.0),  # the worker's local time is 9 h behind the reaper's
        ("Asia/Tokyo", 0.0, "Asia/Tokyo", 600.0),  # the reaper's clock runs 10 min ahead
        ("Asia/Tokyo", 600.0, "UTC", 0.0),  # the worker is in Tokyo and its clock runs 10 min ahead
    ],
)
def test_a_live_trial_from_another_time_zone_or_a_skewed_clock_is_not_reaped(
    url: str,
    monkeypatch: pytest.MonkeyPatch,
    worker_tz: str,
    worker_clock_offset: float,
    reaper_tz: str,
    reaper_clock_offset: float,
) -> None:
    _marked_study(url, grace=60)
    started = subprocess.run(
        [sys.executable, "-c", _START_A_TRIAL, url, "s", str(worker_clock_offset)],
        env={**os.environ, "TZ": worker_tz},
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert started.stdout.strip() == "0"
    real = time.time
    with _local_timezone(reaper_tz):
        monkeypatch.setattr(time, "time", lambda: real() + reaper_clock_offset)
        study = optuna.load_study(study_name="s", storage=url)
        assert reap_orphans(study, grace_period=60.0) == []
        assert reap_orphans(study, grace_period=60.0) == []
    monkeypatch.undo()
    assert [t.state for t in study.get_trials()] == [TrialState.RUNNING]


def test_a_heartbeating_trial_is_never_reaped(url: str) -> None:
    study = _marked_study(url)
    tid = _orphan(study)
    assert reap_orphans(study, grace_period=0.5) == []  # seen without a heartbeat…
    storage = study_storage(study)
    storage.record_heartbeat(tid)  # type: ignore[attr-defined]  # …then its (slow) worker starts beating
    time.sleep(0.8)
    storage.record_heartbeat(tid)  # type: ignore[attr-defined]
    assert reap_orphans(study, grace_period=0.5) == []
    assert study.get_trials()[0].state == TrialState.RUNNING


def test_a_process_with_a_shorter_grace_period_does_not_fail_live_trials(url: str) -> None:
    """The study says heartbeats may be 3 s apart (grace 10 s); a reaper whose own storage has a 1 s
    grace period (an old spec) must not call a trial dead whose heartbeat is 2 s old."""
    ours = HeartbeatSettings(interval=3, grace_period=10)
    study = optuna.create_study(study_name="s", storage=open_optuna_storage(url, heartbeat=ours))
    mark_study(study, ours)
    tid = _orphan(study)
    study_storage(study).record_heartbeat(tid)  # type: ignore[attr-defined]
    time.sleep(2.0)
    impatient = HeartbeatSettings(interval=1, grace_period=1)
    other = optuna.load_study(study_name="s", storage=open_optuna_storage(url, heartbeat=impatient))
    assert reap_orphans(other, grace_period=1.0) == []
    assert other.get_trials()[0].state == TrialState.RUNNING


def test_max_retry_is_respected(url: str) -> None:
    study = _marked_study(url, max_retry=2)
    storage = study_storage(study)
    tid = _orphan(study)
    # this trial is already the second retry of trial 0 (retry history 0 → 1 → this one)
    storage.set_trial_system_attr(tid, "failed_trial", 0)
    storage.set_trial_system_attr(tid, "retry_history", [0, 1])
    reap_orphans(study, grace_period=0.5)
    time.sleep(0.8)
    assert reap_orphans(study, grace_period=0.5) == [0]
    assert [t.state for t in study.get_trials()] == [TrialState.FAIL]  # failed, not re-queued a third time
    # and max_retry=0 never re-queues
    _orphan(study)
    reap_orphans(study, grace_period=0.5, max_retry=0)
    time.sleep(0.8)
    assert reap_orphans(study, grace_period=0.5, max_retry=0) == [1]
    assert [t.state for t in study.get_trials()] == [TrialState.FAIL, TrialState.FAIL]


def test_a_trial_that_finished_meanwhile_is_skipped(url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    study = _marked_study(url)
    tid = _orphan(study)
    reap_orphans(study, grace_period=0.5)
    time.sleep(0.8)
    storage = study_storage(study)
    original = storage.set_trial_state_values

    def finish_first(trial_id: int, state: TrialState, values: object = None) -> bool:
        original(trial_id, TrialState.COMPLETE, [1.0])  # its worker completes it just before the reaper's update
        return original(trial_id, state, values)  # type: ignore[arg-type]

    monkeypatch.setattr(storage, "set_trial_state_values", finish_first)
    assert reap_orphans(study, grace_period=0.5) == []  # UpdateFinishedTrialError is not an error here
    monkeypatch.undo()
    assert [t.state for t in study.get_trials()] == [TrialState.COMPLETE]  # and nothing was re-queued
    assert study.get_trials()[0].number == 0 and tid >= 0


def test_a_plain_optuna_study_is_left_alone(url: str) -> None:
    """A study autorl did not create (no heartbeats, no mark) may run trials without heartbeats."""
    study = optuna.create_study(study_name="plain", storage=url)
    trial = study.ask()
    trial.suggest_float("x", 0.0, 1.0)
    assert reap_orphans(study, grace_period=0.1) == []
    time.sleep(0.5)
    assert reap_orphans(study, grace_period=0.1) == []
    assert [t.state for t in study.get_trials()] == [TrialState.RUNNING]


def _beating(study: optuna.Study, tid: int, stop: threading.Event) -> threading.Thread:
    """A live worker's heartbeat thread for trial ``tid`` (every second, as interval=1 says)."""
    storage = study_storage(study)

    def beat() -> None:
        while not stop.is_set():
            storage.record_heartbeat(tid)  # type: ignore[attr-defined]
            stop.wait(1.0)

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    return thread


def test_a_worker_whose_budget_is_met_waits_out_a_dead_trial_and_returns_its_retry(url: str) -> None:
    """A trial killed after its last heartbeat, with a live one beside it: the dead one is failed and
    re-queued within the grace period; the live one is not waited for past its next beat."""
    study = _marked_study(url, grace=2)
    dead, live = _orphan(study, 0.1), _orphan(study, 0.9)
    study_storage(study).record_heartbeat(dead)  # type: ignore[attr-defined]  # …then its worker was killed
    stop = threading.Event()
    thread = _beating(study, live, stop)
    lines: list[str] = []
    start = time.monotonic()
    try:
        assert await_peers(study, log=lines.append) == 1  # the dead trial's retry, WAITING to be run
    finally:
        stop.set()
        thread.join()
    waited = time.monotonic() - start
    assert 1.0 < waited < 2 + 2 * 1 + 5  # past the dead one's grace period, not past the deadline
    states = {trial_id(t): t.state for t in study.get_trials()}
    assert states[dead] == TrialState.FAIL and states[live] == TrialState.RUNNING
    retry = study.get_trials(states=(TrialState.WAITING,))
    assert [t.params for t in retry] == [{"x": 0.1}]
    assert lines == ["budget met; waiting for trials [0, 1] to beat or go stale (grace period 2s)"]  # said once


def test_a_worker_does_not_wait_for_live_peers(url: str) -> None:
    study = _marked_study(url, grace=30)
    live = _orphan(study)
    stop = threading.Event()
    thread = _beating(study, live, stop)
    start = time.monotonic()
    try:
        assert await_peers(study) == 0
    finally:
        stop.set()
        thread.join()
    assert time.monotonic() - start < 5  # its heartbeat advanced within one interval (not the 30 s grace)
    assert study.get_trials()[0].state == TrialState.RUNNING


def test_an_orphan_without_a_heartbeat_is_waited_for_only_in_a_study_autorl_drives(url: str) -> None:
    study = _marked_study(url, grace=1)
    _orphan(study)
    assert await_peers(study) == 1  # reaped by reap_orphans and re-queued
    plain = optuna.create_study(
        study_name="plain", storage=open_optuna_storage(url, heartbeat=HeartbeatSettings(interval=1, grace_period=1))
    )
    _orphan(plain)
    start = time.monotonic()
    assert await_peers(plain) == 0  # not ours to judge: no wait, left RUNNING
    assert time.monotonic() - start < 1.0
    assert [t.state for t in plain.get_trials()] == [TrialState.RUNNING]
    assert await_peers(optuna.create_study()) == 0  # in-memory: no heartbeats


def test_await_peers_gives_up_at_its_deadline(url: str) -> None:
    """A trial that does not beat as the study says (another process's storage, a stuck clock) is left
    after grace + 2 × interval + 5 s, with a line saying so."""
    study = _marked_study(url, grace=2)
    _orphan(study)
    now = [0.0]
    lines: list[str] = []

    def fast_sleep(seconds: float) -> None:
        now[0] += 100.0  # past the deadline after one poll; reap_orphans's own clock has not moved

    assert await_peers(study, log=lines.append, clock=lambda: now[0], sleep=fast_sleep) == 0
    assert "leaving them" in lines[-1]
    assert study.get_trials()[0].state == TrialState.RUNNING
