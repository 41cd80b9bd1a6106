"""Export: a trial's policy, CVAE and model card, written as files that outlive the study.

This module owns getting a trial back out of the study. :func:`rebuild_run_spec` rebuilds the
exact :class:`~autorl.run.RunSpec` a trial ran (retraining, :mod:`autorl.study.outputs._retrain`, reruns
it), and :func:`export_trial` writes a trial's kept ``policy.d3`` (``d3rlpy.load_learnable`` and
``autorl evaluate`` read it), its CVAE weights and metadata, and a ``model_card.json`` with its
tuning, held-out test and retraining scores.

It writes no trial user attrs; it reads those of :mod:`autorl.study.outputs._keep`,
:mod:`autorl.study.outputs._heldout` and the ``retrain_*`` ones (:data:`RETRAIN_ATTRS`, defined here for
the model card and written by :func:`~autorl.study.outputs._retrain.retrain_trial`), reading the trials
fresh from the database.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import optuna
from optuna.trial import FrozenTrial, TrialState

from autorl._fs import atomic_write_bytes, atomic_write_text
from autorl.errors import AutorlError, ConfigError, SpecError
from autorl.latent import CVAEConfig, CVAERegistry
from autorl.policy import PolicyConfig
from autorl.run import RunSpec
from autorl.study._spec import StudySpec
from autorl.study._trials import build_run_spec, suggest_trial, tuning_evaluation
from autorl.study.outputs._heldout import TEST_ATTRS
from autorl.study.outputs._keep import (
    POLICY_CONFIG_ATTR,
    POLICY_MEMBER_ATTR,
    SEEDS_ATTR,
    artifact_store_for,
    fresh_trials,
    kept_policy_id,
    load_kept_policy,
    no_complete_reason,
    seed_policy_ids,
    top_trials,
)

if TYPE_CHECKING:
    from autorl._optuna_compat import ArtifactStore

__all__ = [
    "RETRAIN_ATTRS",
    "cvae_key_of",
    "export_trial",
    "pick_trial",
    "rebuild_run_spec",
    "registry_for",
]

RETRAIN_ATTRS = (
    "retrain_train_seeds",
    "retrain_rewards",
    "retrain_success_rates",
    "retrain_reward_mean",
    "retrain_ci_low",
    "retrain_ci_high",
    "retrain_test_seeds",
    "retrain_episodes",
)
"""Trial user attrs written by :func:`~autorl.study.outputs._retrain.retrain_trial` (rewards: mean test reward per
training seed); defined here because the model card reads them."""
MODEL_CARD_SCHEMA = 1


# -- rebuilding a trial's run ------------------------------------------------------------------
def _config_of(trial: FrozenTrial) -> PolicyConfig | None:
    data = trial.user_attrs.get(POLICY_CONFIG_ATTR)
    if not isinstance(data, dict):
        return None
    try:
        return PolicyConfig.from_dict(data)
    except (ConfigError, TypeError, ValueError) as exc:
        raise AutorlError(f"trial {trial.number}: unreadable {POLICY_CONFIG_ATTR} user attr ({exc})") from None


def rebuild_run_spec(spec: StudySpec, trial: FrozenTrial) -> RunSpec:
    """The trial's :class:`~autorl.run.RunSpec`, rebuilt as the objective built it.

    :func:`~autorl.study._trials.suggest_trial` is replayed on the finished trial (a ``FrozenTrial`` answers
    each ``suggest_*`` with its recorded value, and refuses a name or range it does not hold);
    the fixed values come from ``spec``. The policy config is the trial's ``policy_config``
    user attr when it has one (also a Python ``search_space``'s), else the spec's policy space.

    Raises:
        SpecError: the trial's params do not fit the spec (another spec: pass the study's).
    """
    config = _config_of(trial)
    space = None
    if config is not None:
        fixed = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
        space = lambda _t: dict(fixed)  # noqa: E731
    try:
        latent, policy = suggest_trial(spec, cast(optuna.Trial, trial), search_space=space)
        return build_run_spec(spec, latent, policy)
    except (ValueError, TypeError, ConfigError) as exc:
        raise SpecError(
            f"trial {trial.number}: its params do not fit this spec's search space ({exc}); "
            "use the spec the study was run with (the study's stored spec, or --spec FILE)"
        ) from None


def registry_for(spec: StudySpec, store: ArtifactStore | None = None) -> CVAERegistry:
    return CVAERegistry(storage=spec.storage_url, artifacts=store if store is not None else spec.artifacts_dir)


def cvae_key_of(spec: StudySpec, run_spec: RunSpec, registry: CVAERegistry) -> str:
    """The CVAE key ``run_spec`` gives (distilling through the spec's cache; nothing is trained)."""
    from autorl.distill import distill_dataset
    from autorl.run import DatasetCache

    assert isinstance(run_spec.cvae, CVAEConfig)
    dataset = DatasetCache().get(run_spec.dataset)
    subset = (
        None
        if run_spec.distill is None
        else distill_dataset(dataset, run_spec.distill, cache_dir=spec.cache_dir, progress=False)
    )
    return registry.key_for(
        run_spec.cvae,
        subset.dataset if subset is not None else dataset,
        source_key=subset.cache_key if subset is not None else None,
    )


# -- export ------------------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    import d3rlpy
    import torch

    from autorl import __version__

    return {
        "autorl": __version__,
        "torch": str(torch.__version__),
        "d3rlpy": str(d3rlpy.__version__),
        "optuna": str(optuna.__version__),
    }


def _trial(study: optuna.Study, number: int) -> FrozenTrial:
    for t in fresh_trials(study):
        if t.number == number:
            return t
    raise AutorlError(f"study {study.study_name!r} has no trial {number}")


def pick_trial(study: optuna.Study, trial: int | None, best: bool) -> FrozenTrial:
    if (trial is None) == (not best):
        raise SpecError("give exactly one of --trial N or --best")
    if best:
        top = top_trials(study, 1)
        if not top:
            raise AutorlError(f"{no_complete_reason(study)}: nothing to export")
        return top[0]
    assert trial is not None
    t = _trial(study, trial)
    if t.state != TrialState.COMPLETE:
        nothing = no_complete_reason(study)
        raise AutorlError(
            f"trial {trial} is {t.state.name}; only COMPLETE trials have a policy and a configuration to use"
            + (f" ({nothing})" if nothing else "")
        )
    return t


def _dataset_fingerprint(study: optuna.Study, spec: StudySpec) -> str | None:
    stored = study.user_attrs.get("dataset_fingerprint")
    if isinstance(stored, str):
        return stored
    if spec.dataset_path.is_file():
        from autorl.data import load_dataset

        return load_dataset(spec.dataset_path).fingerprint()
    return None


def _scores(trial: FrozenTrial, spec: StudySpec) -> dict[str, Any]:
    a = trial.user_attrs
    tuning = tuning_evaluation(spec)
    test = None
    if isinstance(a.get("test_reward_mean"), (int, float)):
        test = {k.removeprefix("test_"): a.get(k) for k in TEST_ATTRS}
    retrain = None
    if isinstance(a.get("retrain_reward_mean"), (int, float)):
        retrain = {k.removeprefix("retrain_"): a.get(k) for k in RETRAIN_ATTRS}
    return {
        "tuning": {
            "reward_mean": trial.value,
            "reward_std": a.get("reward_std"),
            "success_rate": a.get("success_rate"),
            "seeds": list(tuning.seeds),
            "episodes": tuning.n_episodes,
        },
        "test": test,
        "retrain": retrain,
    }


def _members(ids: list[str | None]) -> str:
    return ", ".join(str(j) for j, i in enumerate(ids) if i is not None) or "none"


def _seeds_card(trial: FrozenTrial, spec: StudySpec, chosen: int | None) -> dict[str, Any]:
    """The model card's ``seeds``: which of the trial's training seeds this policy is, and every seed's scores."""
    a = trial.user_attrs
    seeds = list(a.get(SEEDS_ATTR) or [])
    values = list(a.get("seed_values") or [None] * len(seeds))
    tests = list(a.get("test_seed_rewards") or [None] * len(seeds))
    best = a.get(POLICY_MEMBER_ATTR)
    return {
        "exported_member": chosen,
        "why": "the seed with the best tuning score" if chosen == best else "chosen with --member",
        "aggregate": spec.budget.seed_aggregate,
        "members": [
            {
                "member": j,
                "seed": seed,
                "tuning_value": values[j] if j < len(values) else None,
                "test_reward_mean": tests[j] if j < len(tests) else None,
            }
            for j, seed in enumerate(seeds)
        ],
    }


def export_trial(
    study: optuna.Study,
    spec: StudySpec,
    *,
    trial: int | None = None,
    best: bool = False,
    out_dir: str | os.PathLike[str],
    force: bool = False,
    artifact_store: ArtifactStore | str | os.PathLike[str] | None = None,
    member: int | None = None,
    all_seeds: bool = False,
) -> Path:
    """Write a trial's policy, CVAE and model card into ``out_dir``; returns the directory.

    A trial of several training seeds (``budget.seeds_per_trial``) kept every seed's policy; the
    one exported is the seed with the best tuning value (``policy_member``), and the model card
    says so and lists every seed with its tuning and test score. ``member`` exports that seed
    instead; ``all_seeds`` writes each seed into ``out_dir/seed-<j>/`` (the same files and card).

    Files (each written atomically):

    * ``policy.d3`` — the kept policy, byte for byte (``d3rlpy.load_learnable`` loads it;
      ``autorl evaluate out_dir/policy.d3`` evaluates it, reading the model card for its task);
    * ``cvae.pt`` — ``torch.save({"encoder": state_dict, "decoder": state_dict})`` of its CVAE
      (tensors only: ``torch.load(..., weights_only=True)`` reads it); ``cvae.json`` — the
      artifact's key, architecture and metadata;
    * ``model_card.json`` — task, dataset fingerprint, CVAE key, the full :class:`PolicyConfig`,
      the trial's run, tuning/test/retraining scores, versions.

    ``best``: the study's best trial by tuning score (Optuna's ``best_trial``).

    Raises:
        SpecError: not exactly one of ``trial``/``best``, or ``out_dir`` is a file or is not
            empty (pass ``force`` to write into it anyway).
        AutorlError: no such COMPLETE trial, no kept policy, or its CVAE is not in the registry.
    """
    import torch

    from autorl.policy._checkpoint import D3_NAME, MODEL_CARD_NAME
    from autorl.policy._d3rlpy import load_d3

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SpecError(f"--out {out}: is a file; give a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise SpecError(f"--out {out}: is not empty; choose another directory or pass --force")
    t = pick_trial(study, trial, best)
    store = artifact_store_for(artifact_store, spec)
    aid = kept_policy_id(t)
    if aid is None:
        load_kept_policy(t, artifact_store=store)  # raises with the reason
    assert aid is not None
    ids = seed_policy_ids(t)
    if all_seeds:
        if member is not None:
            raise SpecError("--member and --all-seeds: give one of them")
        for j, each in enumerate(ids):
            if each is not None:
                export_trial(
                    study, spec, trial=t.number, out_dir=out / f"seed-{j}", force=force, artifact_store=store, member=j
                )
        return out
    chosen = t.user_attrs.get(POLICY_MEMBER_ATTR) if len(ids) > 1 else None
    if member is not None:
        if not 0 <= member < len(ids) or ids[member] is None:
            raise SpecError(f"--member {member}: trial {t.number} kept policies of seed members {_members(ids)}")
        aid, chosen = ids[member], member  # type: ignore[assignment]
    key = t.user_attrs.get("cvae_key")
    if not isinstance(key, str):
        raise AutorlError(f"trial {t.number} records no cvae_key (a coupled run, or not an autorl study)")
    config = _config_of(t)
    run_spec: RunSpec | None = None
    try:
        run_spec = rebuild_run_spec(spec, t)
    except SpecError:
        if config is None:
            raise
    if config is None:
        assert run_spec is not None
        config = run_spec.policy
    seeds = t.user_attrs.get(SEEDS_ATTR)
    if run_spec is not None and isinstance(chosen, int) and isinstance(seeds, list) and chosen < len(seeds):
        run_spec = dataclasses.replace(run_spec, seed=int(seeds[chosen]))  # the exported seed's own run

    from optuna.artifacts import download_artifact

    from autorl.latent._store import validate_artifact_id

    with tempfile.TemporaryDirectory(prefix="autorl-export-") as tmp:
        d3_tmp = Path(tmp) / D3_NAME
        try:
            download_artifact(artifact_store=store, file_path=str(d3_tmp), artifact_id=validate_artifact_id(aid))
        except Exception as exc:
            raise AutorlError(f"trial {t.number}: its policy artifact {aid} cannot be read ({exc})") from None
        learner = load_d3(d3_tmp)  # refuse to export what cannot be loaded
        policy_bytes = d3_tmp.read_bytes()
    with registry_for(spec, store) as registry:
        artifact = registry.load(key)
        entry = registry.show(key)
    buf = io.BytesIO()
    torch.save({"encoder": dict(artifact.encoder_state), "decoder": dict(artifact.decoder_state)}, buf)
    card = {
        "format": "autorl-model-card",
        "schema": MODEL_CARD_SCHEMA,
        "study": study.study_name,
        "trial": t.number,
        "task": spec.task,
        "dataset": {"path": str(spec.dataset_path), "fingerprint": _dataset_fingerprint(study, spec)},
        "cvae": {
            "key": key,
            "artifact_id": entry.artifact_id,
            "subset_key": t.user_attrs.get("subset_key"),
            "architecture": artifact.architecture.to_dict(),
            "steps": artifact.steps,
            "stop_reason": artifact.stop_reason,
            "final_recon_loss": artifact.final_recon_loss,
        },
        "policy": {
            "config": config.to_dict(),
            "mode": learner.mode,
            "artifact_id": aid,
            "policy_steps": t.user_attrs.get("policy_steps"),
            "seed": None if run_spec is None else run_spec.seed,
            "params": dict(t.params),
        },
        "run": None if run_spec is None else run_spec.to_dict(),
        "scores": _scores(t, spec),
        "seeds": _seeds_card(t, spec, chosen) if len(ids) > 1 else None,
        "files": {"policy": D3_NAME, "cvae_weights": "cvae.pt", "cvae_metadata": "cvae.json"},
        "versions": _versions(),
        "exported_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    cvae_meta = {"key": key, "architecture": artifact.architecture.to_dict(), "metadata": artifact.metadata}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / D3_NAME, policy_bytes)
    atomic_write_bytes(out / "cvae.pt", buf.getvalue())
    atomic_write_text(out / "cvae.json", json.dumps(cvae_meta, indent=2, default=str) + "\n")
    atomic_write_text(out / MODEL_CARD_NAME, json.dumps(card, indent=2, default=str) + "\n")
    return out
