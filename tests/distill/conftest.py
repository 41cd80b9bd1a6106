"""Fixtures of the distill tests (helpers live in distill_helpers.py)."""

from __future__ import annotations

import pytest
from distill_helpers import six_episodes

from autorl.data import OfflineDataset


@pytest.fixture
def six() -> OfflineDataset:
    """The worked example: see :func:`distill_helpers.six_episodes`."""
    return six_episodes()
