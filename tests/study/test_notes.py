"""Dashboard notes (autorl.study.outputs._notes): the registry note.

The study note runs in the slow test of :mod:`tests.study.test_outputs`.
"""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest

from autorl.study.outputs._notes import annotate_registry


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path}/outputs.db"


def test_annotate_registry_without_a_registry_study(url: str) -> None:
    optuna.create_study(study_name="x", storage=url)
    assert annotate_registry(url) is None
