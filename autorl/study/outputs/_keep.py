"""Policies kept: a COMPLETE trial's trained PLAS, stored as an Optuna artifact of the trial.

This module owns the policies a study leaves behind. :func:`keep_policy` uploads a COMPLETE
trial's trained PLAS (d3rlpy's ``.d3``) as an Optuna artifact of the trial (optuna-dashboard
lists it on the trial page) and records ``policy_artifact_id`` and ``policy_config``;
:func:`prune_policies` (or the :class:`PolicyPruner` callback) removes the policies of trials
that left the top k (:class:`KeepPolicies`), and of trials that ended PRUNED or FAIL; and
:func:`load_kept_policy` downloads a kept policy and rebuilds its PLAS. PRUNED trials keep
nothing: the objective calls :func:`keep_policy` only on its COMPLETE path.

It is the lowest of the study's output modules (held-out tests :mod:`autorl.study.outputs._heldout`,
export :mod:`autorl.study.outputs._export`, retraining :mod:`autorl.study.outputs._retrain`, dashboard notes
:mod:`autorl.study.outputs._notes`), so it also holds the helpers they share: :func:`fresh_trials` and
:func:`top_trials` read the trials fresh from the database (another process may have written),
and attrs of finished trials go through :func:`autorl._optuna_compat.write_finished_trial_attr`
(Optuna refuses them otherwise).

Trial user attrs written here (a public contract, like those of the objective):
``policy_artifact_id``, ``policy_config``, ``policy_artifact_removed``; for a trial of several
training seeds (:func:`keep_seed_policies`) also ``policy_artifact_ids`` (every seed's),
``policy_member`` and ``policy_seed`` (whose policy ``policy_artifact_id`` is).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from autorl._optuna_compat import rdb_storage, remove_system_attr, study_id, write_finished_trial_attr
from autorl.errors import AutorlError
from autorl.latent import resolve_artifact_store
from autorl.policy import PLASLearner, PolicyConfig
from autorl.study._spec import KeepPolicies, StudySpec

if TYPE_CHECKING:
    from autorl._optuna_compat import ArtifactStore

__all__ = [
    "FAIL_REASON_ATTR",
    "POLICY_ARTIFACT_ATTR",
    "POLICY_CONFIG_ATTR",
    "POLICY_IDS_ATTR",
    "POLICY_MEMBER_ATTR",
    "POLICY_REMOVED_ATTR",
    "SEEDS_ATTR",
    "KeepPolicies",
    "PolicyPruner",
    "artifact_store_for",
    "failure_cause",
    "fresh_trials",
    "keep_policy",
    "keep_seed_policies",
    "kept_policy_id",
    "load_kept_policy",
    "no_complete_reason",
    "prune_policies",
    "removed_policies_line",
    "seed_policy_ids",
    "top_trials",
    "write_trial_attrs",
]

POLICY_ARTIFACT_ATTR = "policy_artifact_id"
"""Trial user attr: the Optuna artifact id of the trial's kept ``.d3`` policy."""
POLICY_CONFIG_ATTR = "policy_config"
"""Trial user attr: the trial's resolved :class:`PolicyConfig` (``to_dict()``)."""
POLICY_IDS_ATTR = "policy_artifact_ids"
"""Trial user attr (a trial of several training seeds): each seed's kept policy artifact id."""
POLICY_MEMBER_ATTR = "policy_member"
"""Trial user attr (several seeds): the member whose policy is ``policy_artifact_id`` (the best tuning value)."""
SEEDS_ATTR = "seeds"
"""Trial user attr (several seeds): each member's training seed."""
POLICY_REMOVED_ATTR = "policy_artifact_removed"
"""Trial user attr: why its kept policy was removed (e.g. ``left the top 5``)."""


# -- trials, read fresh ----------------------------------------------------------------------
def fresh_trials(study: optuna.Study, *, states: Sequence[TrialState] | None = None) -> list[FrozenTrial]:
    """The study's trials read from the database now (not from the study's trial cache, which
    never re-reads a finished trial: another process may have written its attrs since)."""
    trials = rdb_storage(study).get_all_trials(study_id(study), deepcopy=False)
    return [t for t in trials if states is None or t.state in states]


def _sign(study: optuna.Study) -> float:
    return -1.0 if study.direction == optuna.study.StudyDirection.MAXIMIZE else 1.0


def top_trials(study: optuna.Study, k: int | None = None) -> list[FrozenTrial]:
    """COMPLETE trials best first (ties: the earlier trial first); the first ``k`` (None: all)."""
    sign = _sign(study)
    ranked = sorted(
        (t for t in fresh_trials(study, states=(TrialState.COMPLETE,)) if t.value is not None),
        key=lambda t: (sign * float(t.value), t.number),  # type: ignore[arg-type]
    )
    return ranked if k is None else ranked[:k]


FAIL_REASON_ATTR = "fail_reason"
"""Trial user attr: the error a FAIL trial ended with (``RuntimeError: …``). Set only for trials
that failed by an error of their own, not for a killed worker's (those are retried)."""


def _pruner_name(study: optuna.Study) -> str:
    stored = study.user_attrs.get("spec")
    name = stored.get("pruner", {}).get("name") if isinstance(stored, dict) else None
    return str(name) if name else type(study.pruner).__name__


def no_complete_reason(study: optuna.Study) -> str | None:
    """None when the study has a COMPLETE trial; else one line saying why it has none.

    E.g. ``study 'q' has no COMPLETE trial: 8 pruned (by MedianPruner), 0 failed`` or
    ``…: 0 pruned, 3 failed (RuntimeError: boom)``: the pruner that stopped the trials, or the
    error most of the failed trials ended with.
    """
    trials = fresh_trials(study)
    if any(t.state == TrialState.COMPLETE for t in trials):
        return None
    pruned = sum(t.state == TrialState.PRUNED for t in trials)
    failed = [t for t in trials if t.state == TrialState.FAIL]
    line = f"study {study.study_name!r} has no COMPLETE trial: {pruned} pruned"
    line += f" (by {_pruner_name(study)})" if pruned else ""
    line += f", {len(failed)} failed"
    cause = failure_cause(failed)
    return line + (f" ({cause})" if cause else "")


def failure_cause(trials: Sequence[FrozenTrial]) -> str | None:
    """The error most of ``trials`` failed with (their ``fail_reason``), else None."""
    reasons = [str(t.user_attrs[FAIL_REASON_ATTR]) for t in trials if t.user_attrs.get(FAIL_REASON_ATTR)]
    return max(reasons, key=reasons.count) if reasons else None


def write_trial_attrs(study: optuna.Study, trial: FrozenTrial, attrs: dict[str, Any]) -> None:
    """Set user attrs of a trial that may have finished (:func:`autorl._optuna_compat.write_finished_trial_attr`)."""
    for key, value in attrs.items():
        write_finished_trial_attr(study, trial, key, value)


def artifact_store_for(
    artifact_store: ArtifactStore | str | os.PathLike[str] | None, spec: StudySpec | None
) -> ArtifactStore:
    if artifact_store is None:
        if spec is None:
            raise AutorlError("an artifact store is needed (--artifacts)")
        artifact_store = spec.artifacts_dir
    return resolve_artifact_store(artifact_store)


# -- policies kept ---------------------------------------------------------------------------
def keep_policy(
    trial: optuna.Trial,
    learner: PLASLearner,
    *,
    artifact_store: ArtifactStore | str | os.PathLike[str],
    config: PolicyConfig | None = None,
) -> str:
    """Upload a running trial's trained policy (``.d3``) as an artifact of the trial.

    Call it for a trial that completes (the objective's COMPLETE path, before returning its
    value), never for a pruned one. Sets the user attrs ``policy_artifact_id`` and, with
    ``config``, ``policy_config`` (the full :meth:`PolicyConfig.to_dict`, which export and
    retraining read back).

    Returns:
        The artifact id.
    """
    store = resolve_artifact_store(artifact_store)
    artifact_id = _upload(trial, learner, store, f"trial-{trial.number}-policy.d3")
    trial.set_user_attr(POLICY_ARTIFACT_ATTR, artifact_id)
    if config is not None:
        trial.set_user_attr(POLICY_CONFIG_ATTR, config.to_dict())
    return artifact_id


def _upload(trial: optuna.Trial, learner: PLASLearner, store: ArtifactStore, name: str) -> str:
    from optuna.artifacts import upload_artifact

    with tempfile.TemporaryDirectory(prefix="autorl-policy-") as tmp:
        path = Path(tmp) / name
        learner.save_d3(path)
        return str(
            upload_artifact(
                artifact_store=store,
                file_path=str(path),
                study_or_trial=trial,
                mimetype="application/octet-stream",
            )
        )


def keep_seed_policies(
    trial: optuna.Trial,
    learners: Sequence[PLASLearner | None],
    values: Sequence[float | None],
    *,
    artifact_store: ArtifactStore | str | os.PathLike[str],
    config: PolicyConfig | None = None,
) -> list[str | None]:
    """:func:`keep_policy` for a trial of several training seeds: every seed's policy is uploaded.

    ``learners`` and ``values`` are per member (``None``: the seed failed, nothing to keep). Sets
    ``policy_artifact_ids`` (per member, ``None`` for a failed seed), and ``policy_artifact_id``,
    ``policy_member`` and ``policy_seed`` to the member with the best tuning value (the study's
    direction is maximise), which ``autorl export --best`` exports.
    """
    store = resolve_artifact_store(artifact_store)
    ids: list[str | None] = []
    for j, learner in enumerate(learners):
        ids.append(
            None if learner is None else _upload(trial, learner, store, f"trial-{trial.number}-seed-{j}-policy.d3")
        )
    kept = [j for j, aid in enumerate(ids) if aid is not None and values[j] is not None]
    if not kept:
        raise AutorlError(f"trial {trial.number}: no seed finished with a policy to keep")
    best = max(kept, key=lambda j: (float(values[j]), -j))  # type: ignore[arg-type]
    trial.set_user_attr(POLICY_IDS_ATTR, ids)
    trial.set_user_attr(POLICY_ARTIFACT_ATTR, ids[best])
    trial.set_user_attr(POLICY_MEMBER_ATTR, best)
    seeds = trial.user_attrs.get(SEEDS_ATTR)
    if isinstance(seeds, list) and best < len(seeds):
        trial.set_user_attr("policy_seed", seeds[best])
    if config is not None:
        trial.set_user_attr(POLICY_CONFIG_ATTR, config.to_dict())
    return ids


def seed_policy_ids(trial: FrozenTrial) -> list[str | None]:
    """Per training seed, the trial's kept policy artifact id (``None``: that seed failed); one entry
    for a one-seed trial; ``[]`` when nothing is kept (never kept, or removed)."""
    if kept_policy_id(trial) is None:
        return []
    ids = trial.user_attrs.get(POLICY_IDS_ATTR)
    if isinstance(ids, list) and ids:
        return [i if isinstance(i, str) else None for i in ids]
    return [kept_policy_id(trial)]


def kept_policy_id(trial: FrozenTrial) -> str | None:
    """The trial's kept policy artifact id (None: never kept, or removed)."""
    aid = trial.user_attrs.get(POLICY_ARTIFACT_ATTR)
    if not isinstance(aid, str) or POLICY_REMOVED_ATTR in trial.user_attrs:
        return None
    return aid


def prune_policies(
    study: optuna.Study, *, artifact_store: ArtifactStore | str | os.PathLike[str], keep: KeepPolicies
) -> list[int]:
    """Remove the kept policies that ``keep`` no longer allows; returns those trials' numbers.

    ``top-k``: COMPLETE trials ranked below ``k`` (by value, the study's direction; ties keep
    the earlier trial); ``none``: every COMPLETE trial's; any mode: trials that ended PRUNED or
    FAIL. Each removed policy's bytes leave the store (``artifact_store.remove``), its trial gets
    ``policy_artifact_removed`` (``left the top 5``) and its ``artifacts:<id>`` system attr is removed
    (so optuna-dashboard's trial page and Optuna's ``get_all_artifact_meta`` stop listing it). Idempotent, and
    safe to run from several workers at once. Call it after a trial finishes (the
    :class:`PolicyPruner` callback of ``study.optimize``).
    """
    from optuna.artifacts.exceptions import ArtifactNotFound

    from autorl._optuna_compat import ARTIFACTS_ATTR_PREFIX
    from autorl.latent._store import validate_artifact_id

    store = resolve_artifact_store(artifact_store)
    trials = fresh_trials(study)
    reasons: dict[int, str] = {}
    if keep.mode != "all":
        k = keep.k if keep.mode == "top-k" else 0
        for t in top_trials(study)[k:]:
            reasons[t.number] = f"left the top {k}" if k else "policies are not kept (keep_policies: none)"
    for t in trials:
        if t.state in (TrialState.PRUNED, TrialState.FAIL):
            reasons[t.number] = f"trial ended {t.state.name}"
    removed: list[int] = []
    for t in trials:
        _drop_tombstones(study, t)
        aid = kept_policy_id(t)
        if t.number not in reasons or aid is None:
            continue
        for each in dict.fromkeys([aid, *(i for i in seed_policy_ids(t) if i)]):  # every seed's policy
            with contextlib.suppress(ArtifactNotFound):  # removed already (another worker, a dashboard user)
                store.remove(validate_artifact_id(each))
            # the attr goes, not set to null as optuna-dashboard's delete does: Optuna's own
            # get_all_artifact_meta fails on a null (TypeError), the dashboard skips both
            remove_system_attr(study, ARTIFACTS_ATTR_PREFIX + each, trial=t)
        write_finished_trial_attr(study, t, POLICY_REMOVED_ATTR, reasons[t.number])
        removed.append(t.number)
    return removed


def _drop_tombstones(study: optuna.Study, trial: FrozenTrial) -> None:
    """Remove the null ``artifacts:<id>`` attrs that older autorl (and optuna-dashboard's delete)
    left on a trial, so Optuna's ``get_all_artifact_meta`` reads the trial again."""
    from autorl._optuna_compat import ARTIFACTS_ATTR_PREFIX

    for key, value in trial.system_attrs.items():
        if key.startswith(ARTIFACTS_ATTR_PREFIX) and value in (None, "null"):
            remove_system_attr(study, key, trial=trial)


class PolicyPruner:
    """``study.optimize(..., callbacks=[PolicyPruner(store, keep)])``: :func:`prune_policies`
    after each finished trial (a storage error is reported on ``log``, never fails the study;
    removals are not logged one by one: :func:`removed_policies_line` says them once at the end)."""

    def __init__(
        self,
        artifact_store: ArtifactStore | str | os.PathLike[str],
        keep: KeepPolicies,
        *,
        log: Callable[[str], None] | None = None,
        study: optuna.Study | None = None,
    ) -> None:
        self.store = resolve_artifact_store(artifact_store)
        self.keep = keep
        self.log = log or (lambda _m: None)
        self.study = study
        """The study to read and write (default: the one the callback is called with); behind the gRPC
        storage proxy, the same study on the database itself (the proxy caches finished trials)."""
        self.removed: list[int] = []
        """Trials whose policy this pruner removed (the study's end says so in one line: :func:`removed_policies_line`)."""

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        try:
            on_db = self.study if self.study is not None else study
            self.removed += prune_policies(on_db, artifact_store=self.store, keep=self.keep)
        except Exception as exc:  # a blip must not stop the study; the next trial prunes again
            self.log(f"keeping policies: {type(exc).__name__}: {exc}")


def removed_policies_line(study: optuna.Study) -> str | None:
    """One line naming the trials whose kept policy was removed, by reason (None: none was)."""
    by: dict[str, list[int]] = {}
    for t in fresh_trials(study):
        why = t.user_attrs.get(POLICY_REMOVED_ATTR)
        if isinstance(why, str) and t.user_attrs.get(POLICY_ARTIFACT_ATTR):
            by.setdefault(why, []).append(t.number)
    if not by:
        return None
    return "policies removed: " + "; ".join(f"trials {', '.join(map(str, n))} ({why})" for why, n in sorted(by.items()))


def load_kept_policy(
    trial: FrozenTrial, *, artifact_store: ArtifactStore | str | os.PathLike[str], member: int | None = None
) -> PLASLearner:
    """Download a trial's kept ``.d3`` (``optuna.artifacts.download_artifact``) and rebuild its PLAS.

    ``member``: of a trial of several training seeds, that member's policy (default: the kept
    ``policy_artifact_id``, the seed with the best tuning value).

    Raises:
        AutorlError: the trial kept no policy, or it was removed, or that seed has none.
    """
    from optuna.artifacts import download_artifact

    from autorl.latent._store import validate_artifact_id
    from autorl.policy._d3rlpy import load_d3

    aid = kept_policy_id(trial)
    if aid is not None and member is not None:
        ids = seed_policy_ids(trial)
        if not 0 <= member < len(ids) or ids[member] is None:
            raise AutorlError(f"trial {trial.number} kept no policy of seed member {member} (it has {len(ids)})")
        aid = ids[member]
    if aid is None:
        why = trial.user_attrs.get(POLICY_REMOVED_ATTR)
        raise AutorlError(
            f"trial {trial.number} has no kept policy"
            + (f" (removed: {why})" if why else " (it was not kept: keep_policies, or a PRUNED trial)")
        )
    store = resolve_artifact_store(artifact_store)
    with tempfile.TemporaryDirectory(prefix="autorl-policy-") as tmp:
        path = Path(tmp) / "policy.d3"
        try:
            download_artifact(artifact_store=store, file_path=str(path), artifact_id=validate_artifact_id(aid))
        except Exception as exc:
            raise AutorlError(f"trial {trial.number}: its policy artifact {aid} cannot be read ({exc})") from None
        return load_d3(path)
