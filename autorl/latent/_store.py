"""Byte stores behind the registry: any Optuna ``ArtifactStore``.

The registry writes payloads through ``optuna.artifacts.upload_artifact`` into an object
that follows Optuna's ``ArtifactStore`` protocol (``open_reader``/``write``/``remove``):
``FileSystemArtifactStore`` for a directory (the default), ``Boto3ArtifactStore`` for
``s3://bucket``, or :class:`InMemoryArtifactStore` (tests, notebooks). One contract test
suite runs over the filesystem and the in-memory backends.
"""

from __future__ import annotations

import io
import os
import re
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from autorl._optuna_compat import filesystem_store_root
from autorl.errors import ArtifactError, RegistryError

if TYPE_CHECKING:
    from autorl._optuna_compat import ArtifactStore

__all__ = ["InMemoryArtifactStore", "describe_store", "resolve_artifact_store", "validate_artifact_id"]

_ARTIFACT_ID_RE = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")


def validate_artifact_id(artifact_id: object) -> str:
    """Optuna artifact ids are uuid4 strings; anything else (``../x``) is refused."""
    if not isinstance(artifact_id, str) or not _ARTIFACT_ID_RE.match(artifact_id):
        raise ArtifactError(f"invalid artifact id {artifact_id!r}: expected an Optuna uuid4 artifact id")
    return artifact_id


class InMemoryArtifactStore:
    """An Optuna ``ArtifactStore`` that keeps artifacts in a dict (process-local, thread-safe).

    Example:
        >>> import io
        >>> store = InMemoryArtifactStore()
        >>> store.write("a", io.BytesIO(b"hi"))
        >>> store.open_reader("a").read()
        b'hi'
    """

    def __init__(self) -> None:
        self._data: dict[str, bytes] = {}
        self._lock = threading.Lock()

    def open_reader(self, artifact_id: str) -> BinaryIO:
        from optuna.artifacts.exceptions import ArtifactNotFound

        with self._lock:
            try:
                return io.BytesIO(self._data[artifact_id])
            except KeyError:
                raise ArtifactNotFound(f"artifact {artifact_id!r} not found") from None

    def write(self, artifact_id: str, content_body: BinaryIO) -> None:
        body = content_body.read()
        with self._lock:
            self._data[artifact_id] = bytes(body)

    def remove(self, artifact_id: str) -> None:
        from optuna.artifacts.exceptions import ArtifactNotFound

        with self._lock:
            if self._data.pop(artifact_id, None) is None:
                raise ArtifactNotFound(f"artifact {artifact_id!r} not found")

    # test helpers ------------------------------------------------------------------------
    def ids(self) -> list[str]:
        """Ids currently stored."""
        with self._lock:
            return sorted(self._data)

    def corrupt(self, artifact_id: str, data: bytes) -> None:
        """Overwrite an artifact's bytes (used by tests of checksum verification)."""
        with self._lock:
            self._data[artifact_id] = bytes(data)


def _is_store(obj: object) -> bool:
    return all(callable(getattr(obj, m, None)) for m in ("open_reader", "write", "remove"))


def resolve_artifact_store(artifacts: str | os.PathLike[str] | ArtifactStore | Any) -> ArtifactStore:
    """An ``ArtifactStore`` for a directory, an ``s3://bucket`` URL, or an existing store."""
    if isinstance(artifacts, (str, os.PathLike)):
        text = os.fspath(artifacts)
        if text.startswith("s3://"):
            bucket, _, prefix = text[len("s3://") :].partition("/")
            if not bucket or prefix.strip("/"):
                raise RegistryError(
                    f"artifacts: {text!r}: give a bare bucket (s3://bucket); prefixes are not supported "
                    "by optuna's Boto3ArtifactStore"
                )
            try:
                from optuna.artifacts import Boto3ArtifactStore

                return Boto3ArtifactStore(bucket)
            except ImportError as exc:
                raise RegistryError(f"artifacts: {text!r} needs boto3 ({exc})") from None
        from optuna.artifacts import FileSystemArtifactStore

        path = Path(text).expanduser()
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RegistryError(f"artifacts: cannot create artifact directory {text!r} ({exc})") from None
        return FileSystemArtifactStore(base_path=path)
    if _is_store(artifacts):
        store: ArtifactStore = artifacts
        return store
    raise RegistryError(
        f"artifacts: expected a directory, an s3:// URL or an optuna ArtifactStore, got {type(artifacts).__name__}"
    )


def describe_store(store: object) -> str:
    """A short human description (recorded in registry rows; not used to reopen the store)."""
    base = filesystem_store_root(store)
    if base is not None:
        return f"file:{base.resolve()}"
    bucket = getattr(store, "bucket", None)
    if isinstance(bucket, str):
        return f"s3://{bucket}"
    return type(store).__name__
