"""A study never mixes two specs or two datasets silently.

When a study is created, its study user attrs get

* ``spec_hash``: sha256 of the canonical JSON of :func:`spec_identity`, the part of the spec
  that decides what a trial does (task, seed, distill, latent and policy spaces, the resolved
  per-trial budget, sampler, pruner, and the heartbeat settings every worker must share);
  run-time-only fields are left out: the study name, ``base_dir``, the storage URL (and so its
  password) and artifact root, the dataset's path (its content is checked by fingerprint),
  and the study's stopping rules (``budget.n_trials``, ``budget.timeout``);
* ``spec``: the whole validated spec as JSON, the storage URL's password hidden (what the
  identity of a later run is compared with, field by field);
* ``dataset_fingerprint``: the fingerprint of D_full.

Resuming (``autorl optimize``) or joining (``autorl worker``) with a spec or dataset that
differs is refused with a one-line diff (:func:`spec_changed_message`), unless the caller
allows it; then the change (old and new hash or fingerprint, the diff, the time) is appended
to the ``spec_changes`` user attr and the new spec becomes the study's.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from datetime import datetime, timezone
from typing import Any

import optuna

from autorl._fs import sha256_json
from autorl._redact import redact_url
from autorl.errors import SpecError
from autorl.study._spec import StudySpec, parse_spec

__all__ = [
    "CHANGES_ATTR",
    "DATASET_ATTR",
    "SPEC_ATTR",
    "SPEC_HASH_ATTR",
    "dataset_change",
    "open_study",
    "record_identity",
    "redacted_spec",
    "spec_change",
    "spec_diff",
    "spec_hash",
    "spec_identity",
]

SPEC_HASH_ATTR = "spec_hash"
SPEC_ATTR = "spec"
DATASET_ATTR = "dataset_fingerprint"
CHANGES_ATTR = "spec_changes"

_TRIAL_BUDGET = ("policy_steps", "eval_every", "eval_seeds", "eval_episodes")
_SHARED_STORAGE = ("heartbeat_interval", "grace_period", "max_retry")
_FIX = "start a new study (--study-name) or pass --allow-spec-change"


def spec_identity(spec: StudySpec) -> dict[str, Any]:
    """The fields of ``spec`` that decide what its trials do (see the module docstring)."""
    data = spec.model_dump(mode="json")
    for runtime in ("name", "base_dir", "dataset", "evaluation"):  # held-out tests do not change trials
        data.pop(runtime, None)
    storage = data.pop("storage", {}) or {}
    data["budget"] = {k: spec.budget.resolved(k) for k in _TRIAL_BUDGET}
    if spec.budget.seeds_per_trial != 1:  # a trial is then S members: it changes what a trial does
        data["budget"]["seeds_per_trial"] = spec.budget.seeds_per_trial
        data["budget"]["seed_aggregate"] = spec.budget.seed_aggregate  # (absent at S = 1: old hashes hold)
    data["storage"] = {k: storage.get(k) for k in _SHARED_STORAGE}
    return data


def spec_hash(spec: StudySpec) -> str:
    """sha256 of the canonical JSON of :func:`spec_identity`."""
    return sha256_json(spec_identity(spec))


def redacted_spec(spec: StudySpec) -> dict[str, Any]:
    """``spec`` as JSON with the storage URL's password hidden (what the ``spec`` user attr holds)."""
    data = spec.model_dump(mode="json")
    url = data.get("storage", {}).get("url")
    if isinstance(url, str):
        data["storage"]["url"] = redact_url(url)
    return data


def _flatten(value: Any, prefix: str, out: dict[str, Any]) -> dict[str, Any]:
    if isinstance(value, Mapping) and value:
        for k, v in value.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    else:
        out[prefix] = value
    return out


_ABSENT = object()


def _show(value: Any) -> str:
    if value is _ABSENT:
        return "(absent)"
    if isinstance(value, str):
        return value
    return json.dumps(value, ensure_ascii=False)


def spec_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """``path old → new`` for every leaf that differs, in the new spec's order, removed leaves last."""
    a, b = _flatten(old, "", {}), _flatten(new, "", {})
    keys = [*b, *(k for k in a if k not in b)]
    return [
        f"{k} {_show(a.get(k, _ABSENT))} → {_show(b.get(k, _ABSENT))}"
        for k in keys
        if a.get(k, _ABSENT) != b.get(k, _ABSENT)
    ]


def spec_change(attrs: Mapping[str, Any], spec: StudySpec) -> list[str] | None:
    """How ``spec`` differs from the spec a study was created with (its user ``attrs``).

    Returns:
        None when the study records no spec (a study autorl did not create: nothing to compare);
        ``[]`` when it is the same spec; else the diff lines (:func:`spec_diff`). A stored spec
        this autorl cannot read any more is compared by hash alone.
    """
    stored_hash = attrs.get(SPEC_HASH_ATTR)
    stored = attrs.get(SPEC_ATTR)
    new_hash = spec_hash(spec)
    if stored_hash == new_hash:
        return []
    old_identity = None
    if isinstance(stored, dict):
        try:
            old_identity = spec_identity(parse_spec(stored, source="the study's stored spec"))
        except SpecError:
            old_identity = None
    if old_identity is not None:
        return spec_diff(old_identity, spec_identity(spec))  # [] when only the hashing changed (an upgrade)
    if stored_hash is None:
        return None
    return [
        f"spec hash {str(stored_hash)[:12]}… → {new_hash[:12]}… (the stored spec cannot be compared field by field)"
    ]


def dataset_change(attrs: Mapping[str, Any], fingerprint: str) -> tuple[str, str] | None:
    """(stored, current) fingerprints when they differ; None when equal or none is stored."""
    stored = attrs.get(DATASET_ATTR)
    if not isinstance(stored, str) or stored == fingerprint:
        return None
    return stored, fingerprint


def spec_changed_message(diff: list[str]) -> str:
    """``spec changed since the study was created: a.b 1 → 2; …; start a new study … --allow-spec-change``."""
    return f"spec changed since the study was created: {'; '.join(diff)}; {_FIX}"


def dataset_changed_message(change: tuple[str, str], path: str) -> str:
    old, new = change
    return f"dataset changed since the study was created: {path} fingerprint {old[:12]}… → {new[:12]}…; {_FIX}"


def record_identity(
    study: optuna.Study,
    spec: StudySpec,
    fingerprint: str,
    *,
    diff: list[str] | None = None,
    data_change: tuple[str, str] | None = None,
    previous_hash: str | None = None,
) -> None:
    """Write the study's identity attrs; an (allowed) ``diff``/``data_change`` is appended to ``spec_changes``."""
    new_hash = spec_hash(spec)
    if diff or data_change:
        entry: dict[str, Any] = {
            "at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "old_hash": previous_hash,
            "new_hash": new_hash,
            "diff": list(diff or []),
        }
        if data_change is not None:
            entry["old_dataset_fingerprint"], entry["new_dataset_fingerprint"] = data_change
        history = study.user_attrs.get(CHANGES_ATTR)
        study.set_user_attr(CHANGES_ATTR, [*(history if isinstance(history, list) else []), entry])
    study.set_user_attr(SPEC_HASH_ATTR, new_hash)
    study.set_user_attr(SPEC_ATTR, redacted_spec(spec))
    study.set_user_attr(DATASET_ATTR, fingerprint)


def open_study(
    study_name: str,
    *,
    storage: str,
    artifacts: str | os.PathLike[str] | None = None,
    spec_file: str | os.PathLike[str] | None = None,
) -> tuple[optuna.Study, StudySpec]:
    """A finished (or running) study and the spec to act on it with: ``spec_file`` when given, else
    the spec the study stored when ``autorl optimize`` created it; its storage URL is ``storage``,
    its artifact root ``artifacts`` when given (``autorl test``, ``export``, ``retrain``).

    Raises:
        AutorlError: no such database file, an unreachable storage, no such study, or no stored
            spec and no ``spec_file``.
    """
    from autorl._optuna_compat import open_optuna_storage
    from autorl.errors import AutorlError
    from autorl.study._checks import check_storage, sqlite_file
    from autorl.study._spec import load_spec

    db = sqlite_file(storage)
    if db is not None and not db.is_file():  # opening it would create an empty database
        raise AutorlError(f"--storage {redact_url(storage)}: no such database file {db}")
    check_storage(storage)  # unreachable, wrong scheme, no driver: one line
    try:
        study = optuna.load_study(study_name=study_name, storage=open_optuna_storage(storage))
    except KeyError:
        raise AutorlError(f"no study {study_name!r} in {redact_url(storage)}") from None
    if spec_file is not None:
        spec = load_spec(spec_file)
    else:
        stored = study.user_attrs.get(SPEC_ATTR)
        if not isinstance(stored, dict):
            raise AutorlError(
                f"study {study_name!r} stores no spec (it was not created by `autorl optimize`); pass --spec FILE"
            )
        spec = parse_spec(stored, source=f"the spec stored in study {study_name!r}")
    update: dict[str, Any] = {"url": storage}
    if artifacts is not None:
        update["artifacts"] = str(artifacts)
    return study, spec.model_copy(update={"storage": spec.storage.model_copy(update=update)})
