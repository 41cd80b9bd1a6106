"""Atomic writes (autorl._fs): the umask is respected, the directory is fsynced, failures leave no trace."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from autorl import _fs
from autorl._fs import atomic_path, atomic_write_bytes, atomic_write_text, current_umask


@pytest.fixture
def umask() -> Iterator[None]:
    """Restore the process umask after a test that changes it."""
    old = os.umask(0o022)
    os.umask(old)
    yield
    os.umask(old)


@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_respect_the_umask(tmp_path: Path, umask: None, mask: int, mode: int) -> None:
    os.umask(mask)
    assert current_umask() == mask
    atomic_write_text(tmp_path / "a.json", "{}")
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == mode
    with atomic_path(tmp_path / "b.bin") as tmp:  # writers that get a path (h5py, zipfile)
        tmp.write_bytes(b"x")
    assert stat.S_IMODE((tmp_path / "b.bin").stat().st_mode) == mode


def test_current_umask_does_not_change_it(umask: None) -> None:
    os.umask(0o027)
    assert current_umask() == 0o027
    assert current_umask() == 0o027


def test_the_directory_is_fsynced_after_the_rename(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[str] = []
    real_fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        target = os.readlink(f"/proc/self/fd/{fd}") if Path("/proc/self/fd").exists() else str(fd)
        synced.append(target)
        # the rename has happened by the time the directory is synced
        if Path(target) == tmp_path:
            assert (tmp_path / "out.txt").read_text() == "hello"
        real_fsync(fd)

    monkeypatch.setattr(_fs.os, "fsync", recording_fsync)
    atomic_write_text(tmp_path / "out.txt", "hello")
    if not Path("/proc/self/fd").exists():  # pragma: no cover - not Linux
        assert len(synced) == 2
        return
    assert len(synced) == 2
    assert Path(synced[0]).name.startswith(".out.txt.")  # the temp file's data first
    assert Path(synced[1]) == tmp_path  # then the directory holding the rename


def test_a_failed_write_leaves_the_target_and_no_temp_file(tmp_path: Path) -> None:
    target = tmp_path / "keep.txt"
    atomic_write_bytes(target, b"old")

    def write_then_fail() -> None:
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"new")
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        write_then_fail()
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]
