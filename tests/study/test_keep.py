"""Policies kept as trial artifacts (autorl.study.outputs._keep): keep, top-k pruning, the pruner callback.

The tests build studies with ``optuna`` directly, with policy artifacts from a stand-in learner
that writes bytes (:class:`FakeLearner`, :func:`_study`: the other output modules' tests use them too).
"""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from autorl import _optuna_compat as compat
from autorl.errors import ConfigError
from autorl.latent import InMemoryArtifactStore
from autorl.policy import PolicyConfig
from autorl.study.outputs._keep import KeepPolicies, PolicyPruner, fresh_trials, keep_policy, prune_policies


class FakeLearner:
    """Stands in for a PLASLearner where only ``save_d3`` is called."""

    def __init__(self, payload: bytes) -> None:
        self.payload = payload

    def save_d3(self, path: Path) -> None:
        Path(path).write_bytes(self.payload)


def _study(url: str, values: list[float | None], store: InMemoryArtifactStore, *, name: str = "s") -> optuna.Study:
    """A study whose trials end COMPLETE with ``values`` (None: PRUNED), each having kept a policy."""
    study = optuna.create_study(study_name=name, storage=url, direction="maximize")
    for i, v in enumerate(values):
        trial = study.ask()
        keep_policy(trial, FakeLearner(f"policy {i}".encode()), artifact_store=store, config=PolicyConfig())  # type: ignore[arg-type]
        if v is None:
            study.tell(trial, state=TrialState.PRUNED)
        else:
            study.tell(trial, v)
    return study


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path}/outputs.db"


def test_keep_policies_config_validates() -> None:
    assert KeepPolicies() == KeepPolicies(mode="top-k", k=5)
    assert not KeepPolicies(mode="none").keeps_any and KeepPolicies(mode="all").keeps_any
    with pytest.raises(ConfigError, match=r"^KeepPolicies.mode: must be one of"):
        KeepPolicies(mode="best")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^KeepPolicies.k: must be"):
        KeepPolicies(k=0)


def test_keep_policy_uploads_the_d3_as_a_trial_artifact(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0], store)
    t = study.trials[0]
    aid = t.user_attrs["policy_artifact_id"]
    assert store.open_reader(aid).read() == b"policy 0"
    assert t.user_attrs["policy_config"] == PolicyConfig().to_dict()
    meta = optuna.artifacts.get_all_artifact_meta(t, storage=compat.study_storage(study))
    assert [(m.artifact_id, m.filename) for m in meta] == [(aid, "trial-0-policy.d3")]  # on the dashboard's trial page


def test_prune_policies_keeps_the_top_k_and_records_why(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [0.5, 3.0, None, 2.0, 1.0, 2.0], store)
    ids = {t.number: t.user_attrs["policy_artifact_id"] for t in study.trials}
    removed = prune_policies(study, artifact_store=store, keep=KeepPolicies(k=3))
    assert sorted(removed) == [0, 2, 4]  # top 3: trials 1 (3.0), 3 (2.0, earlier), 5 (2.0)
    assert sorted(store.ids()) == sorted(ids[n] for n in (1, 3, 5))
    trials = {t.number: t for t in study.trials}  # the study's own cache sees the writes too
    assert trials[0].user_attrs["policy_artifact_removed"] == "left the top 3"
    assert trials[2].user_attrs["policy_artifact_removed"] == "trial ended PRUNED"
    assert "policy_artifact_removed" not in trials[1].user_attrs
    assert "artifacts:" + ids[0] not in trials[0].system_attrs  # removed, not the null optuna-dashboard writes
    assert prune_policies(study, artifact_store=store, keep=KeepPolicies(k=3)) == []  # idempotent
    trial = study.ask()  # a new best pushes trial 5 out
    keep_policy(trial, FakeLearner(b"new"), artifact_store=store)  # type: ignore[arg-type]
    study.tell(trial, 9.0)
    PolicyPruner(store, KeepPolicies(k=3))(study, study.trials[-1])
    assert fresh_trials(study)[5].user_attrs["policy_artifact_removed"] == "left the top 3"
    assert prune_policies(study, artifact_store=store, keep=KeepPolicies(mode="all")) == []
    assert sorted(prune_policies(study, artifact_store=store, keep=KeepPolicies(mode="none"))) == [1, 3, 6]
    assert store.ids() == []


def test_prune_policies_tolerates_an_artifact_removed_elsewhere(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0, 2.0], store)
    store.remove(study.trials[0].user_attrs["policy_artifact_id"])  # e.g. deleted on the dashboard
    assert prune_policies(study, artifact_store=store, keep=KeepPolicies(k=1)) == [0]


def test_policy_pruner_reports_instead_of_failing(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [1.0, 2.0], store)
    seen: list[str] = []
    pruner = PolicyPruner(store, KeepPolicies(k=1), log=seen.append)
    compat.write_finished_trial_attr(study, study.trials[0], "policy_artifact_id", "../../etc/passwd")
    pruner(study, study.trials[-1])
    assert len(seen) == 1 and "invalid artifact id" in seen[0]


def _listed(study: optuna.Study) -> dict[int, list[str]]:
    """Each trial's artifact ids as Optuna's public API and optuna-dashboard's API list them (asserted equal)."""
    from optuna_dashboard.artifact._backend import list_trial_artifacts

    fresh = optuna.load_study(study_name=study.study_name, storage=compat.rdb_storage(study))  # as another process
    storage = compat.study_storage(fresh)
    study_attrs = storage.get_study_system_attrs(compat.study_id(study))
    by_optuna, by_dashboard = {}, {}
    for t in fresh.get_trials():
        by_optuna[t.number] = sorted(m.artifact_id for m in optuna.artifacts.get_all_artifact_meta(t, storage=storage))
        by_dashboard[t.number] = sorted(m["artifact_id"] for m in list_trial_artifacts(study_attrs, t.system_attrs, t))
    assert by_optuna == by_dashboard
    return by_optuna


def test_removed_policies_leave_optuna_and_the_dashboard_listing_exactly_the_kept_ones(url: str) -> None:
    store = InMemoryArtifactStore()
    study = _study(url, [0.5, 3.0, None, 2.0, 1.0], store)
    ids = {t.number: t.user_attrs["policy_artifact_id"] for t in study.trials}
    prune_policies(study, artifact_store=store, keep=KeepPolicies(k=2))
    assert _listed(study) == {0: [], 1: [ids[1]], 2: [], 3: [ids[3]], 4: []}
    assert sorted(store.ids()) == sorted([ids[1], ids[3]])


def test_an_older_study_with_null_artifact_attrs_still_reads_and_is_mended(url: str) -> None:
    """Studies written before the fix (and a dashboard user's delete) hold ``artifacts:<id>`` = null."""
    store = InMemoryArtifactStore()
    study = _study(url, [1.0, 2.0, 3.0], store)
    old = study.trials[0]
    aid = old.user_attrs["policy_artifact_id"]
    store.remove(aid)
    compat.write_finished_trial_attr(study, old, "artifacts:" + aid, "null", system=True)  # what the old code wrote
    compat.write_finished_trial_attr(study, old, "policy_artifact_removed", "left the top 2")
    with pytest.raises(TypeError):  # Optuna's listing on such a trial, as users hit it
        optuna.artifacts.get_all_artifact_meta(fresh_trials(study)[0], storage=compat.rdb_storage(study))
    assert prune_policies(study, artifact_store=store, keep=KeepPolicies(k=2)) == []  # reads; nothing else to do
    assert _listed(study)[0] == []
