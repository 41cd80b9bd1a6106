"""Worker identity: a number unique within the study for every process that runs its trials.

Every worker, local (``autorl optimize --workers N``) or on another machine (``autorl worker``),
inserts one row into ``autorl_study_workers`` when it joins and gets the next number of that
study (1, 2, …; a unique constraint on (study, number) settles two joining at once). Its
sampler's seed is then ``SeedSequence([seed, number])``, with ``seed`` the spec's
``sampler.kwargs.seed`` or, when that is not given, the spec's ``seed``: a seeded sampler is
reproducible for one worker on a fresh study, and N workers never draw the same sequence
(before, each worker was seeded ``spec.seed + i``, which a ``kwargs.seed`` overrode for all of
them, and remote workers used ``pid % 1000``).
"""

from __future__ import annotations

import os
import random
import socket
import time

import numpy as np
import sqlalchemy as sa

from autorl._db import create_engine, db_now, release_engine, root_cause
from autorl.errors import RegistryError
from autorl.study._ledger import ensure_tables, study_workers

__all__ = ["register_worker", "worker_seed"]

_ATTEMPTS = 60


def worker_seed(seed: int, worker: int) -> int:
    """The sampler seed of worker number ``worker``: ``SeedSequence([seed, worker]).generate_state(1)[0]``."""
    entropy = [int(seed) & (2**64 - 1), int(worker)]  # SeedSequence takes non-negative integers
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def register_worker(url: str, study_name: str) -> int:
    """Record this process as a worker of ``study_name`` in the database at ``url``; its number (from 1).

    Raises:
        RegistryError: the row could not be written after many attempts (the root cause is named).
    """
    engine = create_engine(url)
    try:
        ensure_tables(engine)
        c = study_workers.c
        last: BaseException | None = None
        for attempt in range(_ATTEMPTS):
            try:
                with engine.begin() as conn:
                    taken = conn.execute(
                        sa.select(sa.func.coalesce(sa.func.max(c.worker), 0)).where(c.study_name == study_name)
                    ).scalar_one()
                    number = int(taken) + 1
                    conn.execute(
                        study_workers.insert().values(
                            study_name=study_name,
                            worker=number,
                            host=socket.gethostname()[:255],
                            pid=os.getpid(),
                            joined_at=db_now(engine),
                        )
                    )
                return number
            except sa.exc.DBAPIError as exc:  # another worker took the number (or held the lock): again
                last = exc
                time.sleep(min(1.0, 0.02 * (attempt + 1)) * (0.5 + random.random()))
        cause = str(root_cause(last)).strip().splitlines() if last is not None else []
        raise RegistryError(
            f"registering a worker of study {study_name!r} failed after {_ATTEMPTS} attempts"
            + (f": {cause[0]}" if cause else "")
        )
    finally:
        release_engine(engine)
