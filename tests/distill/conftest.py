"""Fixtures of the distill tests (helpers live in distill_helpers.py)."""

from __future__ import annotations

import pytest

from autorl.data import OfflineDataset
from tests.distill.distill_helpers import six_episodes


@pytest.fixture
def six() -> OfflineDataset:
    """The worked example: see :func:`distill_helpers.six_episodes`."""
    return six_episodes()
