"""The Optuna storage autorl opens: :class:`RetryingRDBStorage` and :func:`open_optuna_storage`.

Here, inside :mod:`autorl._optuna_compat`, because ``RetryingRDBStorage`` overrides private
``RDBStorage`` methods that ``_CachedStorage`` calls on its backend (``_create_new_trial``,
``_get_trials``, ``_set_trial_param``, ``_get_best_trial_id``, ``_get_stale_trial_ids``; Optuna
4.9.0), and only this package may touch Optuna's private names (``tests/test_layout.py``;
``tests/test_optuna_compat.py`` checks that ``_CachedStorage`` still reaches each of them). The
policy it applies (what a blip is, how long it is retried, the engine settings) is
:mod:`autorl._db`'s; each override here is a two-line delegation to it.

**Size.** One class whose ~230 lines are one method per Optuna storage call, each the same
two-line delegation to the retry rule: one concept that does not split.
"""

from __future__ import annotations

import copy
import datetime as dt
import logging
import math
import uuid
import warnings
from collections.abc import Callable, Container, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

from autorl._db import (
    HeartbeatSettings,
    adopt_pool,
    create_engine,
    describe_error,
    engine_kwargs_for,
    is_transient,
    release_engine,
    retry_transient,
    retrying,
)

if TYPE_CHECKING:  # Optuna is imported on first use: `import autorl.latent` stays light
    import optuna

    class RetryingRDBStorage(optuna.storages.RDBStorage):
        """Defined by ``_define_retrying_storage`` on first use (module ``__getattr__``)."""

        retry_seconds: float | None


__all__ = ["CREATE_TOKEN_ATTR", "RetryingRDBStorage", "open_optuna_storage"]

_log = logging.getLogger("autorl.db")
T = TypeVar("T")

CREATE_TOKEN_ATTR = "autorl:create_token"
"""Trial system attribute that makes :class:`RetryingRDBStorage`'s trial creation idempotent."""

_RETRYING_STORAGE: Any = None


def __getattr__(name: str) -> Any:
    """``RetryingRDBStorage``, defined on first use (Optuna is imported lazily)."""
    if name == "RetryingRDBStorage":
        return _retrying_storage_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _same_values(stored: list[float] | None, wanted: Sequence[float] | None) -> bool:
    if wanted is None:
        return True
    if stored is None or len(stored) != len(wanted):
        return False
    return all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in zip(stored, wanted, strict=True))


def _retrying_storage_class() -> type[optuna.storages.RDBStorage]:
    global _RETRYING_STORAGE
    if _RETRYING_STORAGE is None:
        _RETRYING_STORAGE = _define_retrying_storage()
    cls: type[optuna.storages.RDBStorage] = _RETRYING_STORAGE
    return cls


def _define_retrying_storage() -> type[optuna.storages.RDBStorage]:
    import optuna
    from optuna.distributions import BaseDistribution
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.study import StudyDirection
    from optuna.trial import FrozenTrial, TrialState

    class RetryingRDBStorage(optuna.storages.RDBStorage):
        """An ``RDBStorage`` whose calls outlive a database blip (DESIGN.md §5).

        Every call a running trial makes — its heartbeat, reports, attributes, reads, the final
        state — retries transient errors (:func:`is_transient`: connection dropped, server
        restarting, SQLite locked) with backoff for up to ``retry_seconds`` (default
        :func:`retry_seconds`, 30 s). Without it, Optuna's heartbeat thread dies on the first
        failed ``record_heartbeat`` (``HeartbeatThread._record_heartbeat`` has no ``try``), the
        trial goes stale while its worker still trains it, and the next worker's
        ``fail_stale_trials`` FAILs it; any other failed call FAILs the trial or kills the worker.

        Each retried call is idempotent: attributes, params and intermediate values are
        upserts, heartbeats and reads repeat harmlessly, and ``set_trial_state_values`` whose
        first attempt committed before its connection dropped is recognised on the retry
        (``UpdateFinishedTrialError`` on a trial already in the requested state and values
        counts as success).

        **Trial creation** is never retried blindly: a retry of an insert that had committed
        would leave a second RUNNING trial that nobody runs. :meth:`_create_new_trial` tags the
        new trial with a fresh token (system attribute :data:`CREATE_TOKEN_ATTR`); after a
        transient failure it first looks the token up and returns that trial if the insert
        had committed, and only then tries again. (Optuna's own ``_create_new_trial`` also
        retries ``StorageInternalError`` up to five times inside one call; that loop is
        Optuna's and is left as it is.) A WAITING → RUNNING transition (``study.ask`` popping
        an enqueued trial) whose commit was lost reads as "someone else took it": that trial
        stays RUNNING without a heartbeat and the runner's reaper re-queues it.

        Private Optuna methods overridden here because ``_CachedStorage`` calls them on its
        backend (checked against Optuna 4.9.0, tested in ``tests/test_optuna_compat.py``):
        ``_create_new_trial``, ``_get_trials`` (behind ``get_all_trials``), ``_set_trial_param``,
        ``_get_best_trial_id``, ``_get_stale_trial_ids``.
        """

        retry_seconds: float | None

        def __init__(self, url: str, *, retry_seconds: float | None = None, **kwargs: Any) -> None:
            super().__init__(url, **kwargs)
            self.retry_seconds = retry_seconds
            self._adopt_pool()

        def __getstate__(self) -> dict[Any, Any]:
            state = super().__getstate__()  # the process's pool does not travel: the new process has its own
            state["engine_kwargs"] = {k: v for k, v in state["engine_kwargs"].items() if k != "pool"}
            return state

        def __setstate__(self, state: dict[Any, Any]) -> None:
            state = {**state, "engine_kwargs": {**state["engine_kwargs"], **engine_kwargs_for(state["url"])}}
            super().__setstate__(state)
            self._adopt_pool()

        def _adopt_pool(self) -> None:
            if self.engine.dialect.name != "sqlite":
                # the engine draws on the process's budgeted pool, whose own engine retries reconnects
                adopt_pool(self.engine)

        def _retry(self, what: str, fn: Callable[[], T]) -> T:
            return retry_transient(what, fn, seconds=self.retry_seconds)

        # -- heartbeat: never kills the heartbeat thread over a blip -----------------------
        def record_heartbeat(self, trial_id: int) -> None:
            beat = super().record_heartbeat
            try:
                self._retry(f"trial {trial_id}: recording a heartbeat", lambda: beat(trial_id))
            except Exception as exc:
                if not is_transient(exc):
                    raise
                # the thread beats again after its interval; raising would end it for good
                _log.warning(
                    "trial %d: heartbeat not recorded (%s); trying again next beat", trial_id, describe_error(exc)
                )

        def _get_stale_trial_ids(self, study_id: int) -> list[int]:
            stale = super()._get_stale_trial_ids
            return self._retry("looking for stale trials", lambda: stale(study_id))

        # -- trials --------------------------------------------------------------------------
        def _create_new_trial(self, study_id: int, template_trial: FrozenTrial | None = None) -> FrozenTrial:
            create = super()._create_new_trial
            token = uuid.uuid4().hex
            if template_trial is None:
                template = FrozenTrial(
                    number=-1,
                    state=TrialState.RUNNING,
                    value=None,
                    values=None,
                    datetime_start=dt.datetime.now(),
                    datetime_complete=None,
                    params={},
                    distributions={},
                    user_attrs={},
                    system_attrs={},
                    intermediate_values={},
                    trial_id=-1,
                )
            else:
                template = copy.deepcopy(template_trial)
            template.system_attrs = {**template.system_attrs, CREATE_TOKEN_ATTR: token}
            failed = False

            def attempt() -> FrozenTrial:
                nonlocal failed
                if failed:  # did the failed attempt commit after all?
                    for trial in super(RetryingRDBStorage, self)._get_trials(study_id, None, set(), -1):
                        if trial.system_attrs.get(CREATE_TOKEN_ATTR) == token:
                            return trial
                try:
                    return create(study_id, template)
                except Exception as exc:
                    failed = failed or is_transient(exc)
                    raise

            return self._retry("creating a trial", attempt)

        def set_trial_state_values(
            self, trial_id: int, state: TrialState, values: Sequence[float] | None = None
        ) -> bool:
            set_state = super().set_trial_state_values
            failed = False

            def attempt() -> bool:
                nonlocal failed
                try:
                    return set_state(trial_id, state, values)
                except UpdateFinishedTrialError:
                    if failed:  # the failed attempt had committed: is the trial as we wanted it?
                        stored = self.get_trial(trial_id)
                        if stored.state == state and _same_values(stored.values, values):
                            return True
                    raise
                except Exception as exc:
                    failed = failed or is_transient(exc)
                    raise

            return self._retry(f"trial {trial_id}: setting its state to {state.name}", attempt)

        def set_trial_intermediate_value(self, trial_id: int, step: int, intermediate_value: float) -> None:
            fn = super().set_trial_intermediate_value
            self._retry(f"trial {trial_id}: reporting step {step}", lambda: fn(trial_id, step, intermediate_value))

        def set_trial_user_attr(self, trial_id: int, key: str, value: Any) -> None:
            fn = super().set_trial_user_attr
            self._retry(f"trial {trial_id}: setting user attr {key!r}", lambda: fn(trial_id, key, value))

        def set_trial_system_attr(self, trial_id: int, key: str, value: Any) -> None:
            fn = super().set_trial_system_attr
            self._retry(f"trial {trial_id}: setting system attr {key!r}", lambda: fn(trial_id, key, value))

        def _set_trial_param(
            self,
            trial_id: int,
            param_name: str,
            param_value_internal: float,
            distribution: BaseDistribution,
            previous_distribution: BaseDistribution | None,
        ) -> None:
            fn = super()._set_trial_param
            self._retry(
                f"trial {trial_id}: setting param {param_name!r}",
                lambda: fn(trial_id, param_name, param_value_internal, distribution, previous_distribution),
            )

        def get_trial(self, trial_id: int) -> FrozenTrial:
            fn = super().get_trial
            return self._retry(f"reading trial {trial_id}", lambda: fn(trial_id))

        def _get_trials(
            self,
            study_id: int,
            states: Container[TrialState] | None,
            included_trial_ids: set[int],
            trial_id_greater_than: int,
        ) -> list[FrozenTrial]:
            fn = super()._get_trials
            return self._retry(
                "reading trials", lambda: fn(study_id, states, included_trial_ids, trial_id_greater_than)
            )

        def get_trial_id_from_study_id_trial_number(self, study_id: int, trial_number: int) -> int:
            fn = super().get_trial_id_from_study_id_trial_number
            return self._retry("reading a trial id", lambda: fn(study_id, trial_number))

        def get_trial_param(self, trial_id: int, param_name: str) -> float:
            fn = super().get_trial_param
            return self._retry(f"trial {trial_id}: reading param {param_name!r}", lambda: fn(trial_id, param_name))

        def get_trial_user_attrs(self, trial_id: int) -> dict[str, Any]:
            fn = super().get_trial_user_attrs
            return self._retry(f"trial {trial_id}: reading user attrs", lambda: fn(trial_id))

        def get_trial_system_attrs(self, trial_id: int) -> dict[str, Any]:
            fn = super().get_trial_system_attrs
            return self._retry(f"trial {trial_id}: reading system attrs", lambda: fn(trial_id))

        def _get_best_trial_id(self, study_id: int, direction: StudyDirection) -> int:
            fn = super()._get_best_trial_id
            return self._retry("reading the best trial", lambda: fn(study_id, direction))

        # -- studies -------------------------------------------------------------------------
        def get_study_id_from_name(self, study_name: str) -> int:
            fn = super().get_study_id_from_name
            return self._retry(f"reading study {study_name!r}", lambda: fn(study_name))

        def get_study_name_from_id(self, study_id: int) -> str:
            fn = super().get_study_name_from_id
            return self._retry(f"reading study {study_id}", lambda: fn(study_id))

        def get_study_directions(self, study_id: int) -> list[StudyDirection]:
            fn = super().get_study_directions
            return self._retry(f"reading study {study_id}'s directions", lambda: fn(study_id))

        def get_study_user_attrs(self, study_id: int) -> dict[str, Any]:
            fn = super().get_study_user_attrs
            return self._retry(f"reading study {study_id}'s user attrs", lambda: fn(study_id))

        def get_study_system_attrs(self, study_id: int) -> dict[str, Any]:
            fn = super().get_study_system_attrs
            return self._retry(f"reading study {study_id}'s system attrs", lambda: fn(study_id))

        def set_study_user_attr(self, study_id: int, key: str, value: Any) -> None:
            fn = super().set_study_user_attr
            self._retry(f"study {study_id}: setting user attr {key!r}", lambda: fn(study_id, key, value))

        def set_study_system_attr(self, study_id: int, key: str, value: Any) -> None:
            fn = super().set_study_system_attr
            self._retry(f"study {study_id}: setting system attr {key!r}", lambda: fn(study_id, key, value))

        def get_all_studies(self) -> list[Any]:  # list[FrozenStudy] (a private Optuna module)
            fn = super().get_all_studies
            return self._retry("reading the studies", fn)

    RetryingRDBStorage.__module__ = __name__  # picklable: found through the module's __getattr__
    RetryingRDBStorage.__qualname__ = "RetryingRDBStorage"
    return RetryingRDBStorage


def _open_rdb(url: str, heartbeat: HeartbeatSettings | None) -> optuna.storages.RDBStorage:
    import optuna

    storage_cls = _retrying_storage_class()
    if heartbeat is None:
        return storage_cls(url, engine_kwargs=engine_kwargs_for(url))
    with warnings.catch_warnings():  # heartbeats are "experimental" in Optuna since 2.9; we rely on them knowingly
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return storage_cls(
            url,
            engine_kwargs=engine_kwargs_for(url),
            heartbeat_interval=heartbeat.interval,
            grace_period=heartbeat.grace_period,
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                max_retry=heartbeat.max_retry
            ),
        )


def open_optuna_storage(url: str, *, heartbeat: HeartbeatSettings | None = None) -> optuna.storages.RDBStorage:
    """The Optuna storage on ``url`` with the §5 engine settings, created with retries.

    A :class:`RetryingRDBStorage` (an ``RDBStorage``): every call a running trial makes
    outlives a database blip of up to :func:`retry_seconds`. On SQLite the file's folder is
    created and the file switched to WAL (through :func:`create_engine`) before Optuna opens
    it. With ``heartbeat`` the storage records heartbeats and re-queues stale trials up to
    ``heartbeat.max_retry`` times; without it (the CVAE registry) it does neither.

    Raises:
        RegistryError: the URL is refused (not a URL, in-memory SQLite, missing driver), or the
            storage could not be opened after the retries (the message names the root cause).
    """
    engine = create_engine(url)  # refuses bad URLs and missing drivers at once, without retries
    try:
        if engine.dialect.name == "sqlite":
            # one connection runs the pragmas: WAL is persistent per file, so Optuna's own
            # engine (whose sqlite3 timeout of 60 s is its busy timeout) inherits it
            retrying("switching the SQLite storage to WAL", lambda: engine.connect().close())
    finally:
        release_engine(engine)
    return retrying("opening the Optuna storage", lambda: _open_rdb(url, heartbeat))
