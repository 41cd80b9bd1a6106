"""Retraining (autorl.study.outputs._retrain): what it refuses before training.

The whole retraining path runs in the slow test of :mod:`tests.study.test_outputs`.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from autorl.errors import AutorlError, SpecError
from autorl.latent import InMemoryArtifactStore
from autorl.study import StudySpec
from autorl.study.outputs._retrain import retrain_trial
from tests.study.test_keep import _study


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path}/outputs.db"


def test_retrain_refuses_bad_counts(url: str, tiny_spec: StudySpec) -> None:
    study = _study(url, [1.0], InMemoryArtifactStore())
    with pytest.raises(SpecError, match=r"^train_seeds: must be an integer ≥ 1, got 0"):
        retrain_trial(study, tiny_spec, trial=0, train_seeds=0)
    with pytest.raises(SpecError, match=r"^workers: must be at most"):
        retrain_trial(study, tiny_spec, trial=0, workers=1000)
    with pytest.raises(SpecError, match=r"^batch: must be an integer ≥ 1, got 0"):
        retrain_trial(study, tiny_spec, trial=0, batch=0)
    with pytest.raises(SpecError, match=r"^batch: 3 seeds in one batch run in one process; drop workers"):
        retrain_trial(study, tiny_spec, trial=0, batch=3, workers=2)
    with pytest.raises(AutorlError, match="records no CVAE key"):
        retrain_trial(study, tiny_spec, trial=0)
