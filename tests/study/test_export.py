"""Export (autorl.study.outputs._export): rebuilding a trial's run, and what export refuses before writing.

The whole export path (policy, CVAE, model card) runs in the slow test of :mod:`tests.study.test_outputs`.
"""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest

from autorl import _optuna_compat as compat
from autorl.errors import AutorlError, SpecError
from autorl.latent import InMemoryArtifactStore
from autorl.policy import PolicyConfig
from autorl.study import Objective, StudySpec
from autorl.study.outputs._export import export_trial, rebuild_run_spec
from tests.study.test_keep import _study


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path}/outputs.db"


def test_rebuild_run_spec_replays_the_trial(url: str, tiny_spec: StudySpec) -> None:
    study = optuna.create_study(study_name="r", storage=url, direction="maximize")
    objective = Objective(tiny_spec)
    trial = study.ask()
    latent, policy = objective.suggest(trial)
    expected = objective.run_spec(latent, policy)
    study.tell(trial, 1.0)
    frozen = study.trials[0]
    assert rebuild_run_spec(tiny_spec, frozen) == expected
    custom = PolicyConfig(actor_learning_rate=1e-4, batch_size=16, n_critics=3)  # a Python search space's config
    compat.write_finished_trial_attr(study, frozen, "policy_config", custom.to_dict())
    assert rebuild_run_spec(tiny_spec, study.trials[0]).policy == custom
    other = tiny_spec.with_overrides(
        latent={**tiny_spec.model_dump()["latent"], "delta": {"type": "categorical", "choices": [0.2]}}
    )
    with pytest.raises(SpecError, match=r"^trial 0: its params do not fit this spec's search space"):
        rebuild_run_spec(other, study.trials[0])


def test_export_refuses_bad_arguments_before_writing(url: str, tiny_spec: StudySpec, tmp_path: Path) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0, None], store)
    out = tmp_path / "out"
    with pytest.raises(SpecError, match=r"^give exactly one of --trial N or --best$"):
        export_trial(study, tiny_spec, out_dir=out, artifact_store=store)
    with pytest.raises(SpecError, match="give exactly one"):
        export_trial(study, tiny_spec, trial=0, best=True, out_dir=out, artifact_store=store)
    with pytest.raises(AutorlError, match="trial 1 is PRUNED; only COMPLETE trials"):
        export_trial(study, tiny_spec, trial=1, out_dir=out, artifact_store=store)
    with pytest.raises(AutorlError, match="has no trial 7"):
        export_trial(study, tiny_spec, trial=7, out_dir=out, artifact_store=store)
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(SpecError, match=r"is not empty; choose another directory or pass --force"):
        export_trial(study, tiny_spec, best=True, out_dir=out, artifact_store=store)
    (tmp_path / "file").write_text("x")
    with pytest.raises(SpecError, match="is a file"):
        export_trial(study, tiny_spec, best=True, out_dir=tmp_path / "file", artifact_store=store)
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
