"""Bad input found early: what ``autorl optimize`` / ``autorl worker`` check before writing anything.

The runner checks, in this order, and stops at the first problem with a one-line
:class:`~autorl.errors.AutorlError` (the CLI prints ``error: …`` and exits 2):

1. the arguments (:func:`check_counts`: ``n_trials`` ≥ 1, 1 ≤ ``workers`` ≤ :data:`MAX_WORKERS`);
2. the dataset, when its file exists (read and validated, never written), or its collect
   settings when it does not (:func:`existing_dataset`);
3. the artifact root (:func:`check_artifacts`: a file is created and removed there; folders
   the check had to create are removed again);
4. the storage (:func:`check_storage`: one connection, one read).

Only then is a dataset collected, a CVAE trained or a study created, so a typo in a URL or a
read-only artifact folder costs seconds, not a collection run, and leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import sqlalchemy as sa

from autorl._db import check_url, connect_timeout, create_engine, release_engine, root_cause, sqlite_file
from autorl.data import OfflineDataset, check_split, import_source, load_dataset
from autorl.errors import DatasetError, RegistryError, SpecError
from autorl.study._spec import StudySpec

__all__ = [
    "MAX_WORKERS",
    "check_artifacts",
    "check_counts",
    "check_dataset",
    "check_storage",
    "existing_dataset",
    "sqlite_file",
]

MAX_WORKERS = 64
"""Most local worker processes ``autorl optimize --workers`` starts (more is a typo; use ``autorl worker``
on more machines)."""


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_counts(*, n_trials: int | None = None, workers: int | None = None) -> None:
    """Refuse ``n_trials`` < 1 and ``workers`` outside 1…:data:`MAX_WORKERS`.

    Raises:
        SpecError: ``n_trials (--n-trials): must be an integer ≥ 1, got 0``.
    """
    if n_trials is not None and (not _is_int(n_trials) or n_trials < 1):
        raise SpecError(f"n_trials (--n-trials): must be an integer ≥ 1, got {n_trials!r}")
    if workers is not None and (not _is_int(workers) or not 1 <= workers <= MAX_WORKERS):
        raise SpecError(
            f"workers (--workers): must be an integer from 1 to {MAX_WORKERS}, got {workers!r} "
            "(more machines: run `autorl worker` on each)"
        )


def existing_dataset(spec: StudySpec) -> OfflineDataset | None:
    """D_full loaded and checked when its file exists (or converted in memory from its source, not yet
    written); None when it is missing but collectable.

    Raises:
        DatasetError: the file is not a valid dataset, is for another task or another source,
            its holdout split would leave a side empty; or it is missing and the spec has no
            ``dataset.collect`` settings, or its Minari id / d3rlpy file is not there.
    """
    path = spec.dataset_path
    if path.exists():
        dataset = load_dataset(path)
        check_dataset(spec, dataset)
        return dataset
    if spec.dataset.source is not None:  # converted in memory (nothing written) so every width is checked now
        dataset = import_source(spec.dataset.source, task=spec.task)
        check_dataset(spec, dataset)
        return dataset
    if spec.dataset.collect is None:
        raise DatasetError(f"{path}: no such dataset, and no collect settings to create it (add dataset.collect)")
    return None


def check_dataset(spec: StudySpec, dataset: OfflineDataset) -> None:
    """Refuse D_full for another task or source, or one the spec's holdout split cannot divide."""
    path = spec.dataset_path
    if dataset.metadata.task != spec.task:
        raise DatasetError(
            f"{path}: holds {dataset.metadata.task} data but the spec's task is {spec.task}; "
            "set dataset.path to a dataset of this task"
        )
    source = spec.dataset.source
    if source is not None and dataset.metadata.extra.get("source") != source.to_dict():
        raise DatasetError(f"{path}: was not imported from {source}; delete it or set dataset.path elsewhere")
    split = spec.objective.split
    if split is not None:
        check_split(dataset.n_episodes, split, source=str(path))


def check_artifacts(root: str | os.PathLike[str]) -> None:
    """Refuse an artifact root that cannot hold files; leaves nothing behind.

    Creates the missing folders, a temporary file in the root, then removes both again (the
    registry creates the root for real when it first writes).

    Raises:
        RegistryError: ``artifacts: cannot write to <root> (<reason>)``.
    """
    p = Path(root).expanduser()
    missing: list[Path] = []
    q = p
    while not q.exists() and q != q.parent:
        missing.append(q)
        q = q.parent
    if not q.is_dir():
        raise RegistryError(f"artifacts: cannot write to {p} ({q} is not a directory)")
    created: list[Path] = []
    try:
        for d in reversed(missing):
            d.mkdir()
            created.append(d)
        fd, tmp = tempfile.mkstemp(prefix=".autorl-write-check-", dir=p)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise RegistryError(f"artifacts: cannot write to {p} ({exc.strerror or exc})") from None
    finally:
        for d in reversed(created):
            with contextlib.suppress(OSError):
                d.rmdir()


def check_storage(url: str) -> None:
    """Open one connection to the storage and read its table names.

    Raises:
        RegistryError: not a SQLAlchemy URL, an unknown scheme or missing driver, in-memory
            SQLite, or the database cannot be reached or read (``storage: cannot open …: why``).
    """
    check_url(url)
    engine = create_engine(url)
    shown = engine.url.render_as_string(hide_password=True)
    try:
        with engine.connect() as conn:
            sa.inspect(conn).get_table_names()
    except (sa.exc.SQLAlchemyError, OSError) as exc:
        lines = str(root_cause(exc)).strip().splitlines()
        why = lines[0] if lines else type(root_cause(exc)).__name__
        if "timeout" in why.lower() and engine.dialect.name != "sqlite":
            why += f" (no answer within {connect_timeout():g} s: storage.connect_timeout or AUTORL_DB_CONNECT_TIMEOUT)"
        raise RegistryError(f"storage: cannot open {shown}: {why}") from None
    finally:
        release_engine(engine)
