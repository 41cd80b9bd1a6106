"""Dashboard notes: what optuna-dashboard shows of a study and of the CVAE registry.

This module owns making a study readable in optuna-dashboard: :func:`annotate_study` names the
objective (:data:`METRIC_NAME`), links each trial to its CVAE artifact and saves a summary note
(trials by state, the compute ledger's totals, tuning vs held-out test score of the top trials);
:func:`annotate_registry` saves a note on the registry study listing its CVAEs.

Trial user attrs written here (a public contract, like those of the objective):
``cvae_artifact_id`` (:data:`CVAE_ARTIFACT_ATTR`), through
:func:`autorl._optuna_compat.write_finished_trial_attr`; the trials are read fresh from the
database.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from autorl._optuna_compat import write_finished_trial_attr
from autorl.errors import AutorlError
from autorl.latent import CVAERegistry
from autorl.study.outputs._heldout import summarize_tests
from autorl.study.outputs._keep import (
    POLICY_ARTIFACT_ATTR,
    POLICY_REMOVED_ATTR,
    fresh_trials,
    kept_policy_id,
    top_trials,
)

if TYPE_CHECKING:
    from autorl._optuna_compat import ArtifactStore

__all__ = [
    "CVAE_ARTIFACT_ATTR",
    "METRIC_NAME",
    "annotate_registry",
    "annotate_study",
]

CVAE_ARTIFACT_ATTR = "cvae_artifact_id"
"""Trial user attr: the Optuna artifact id of the trial's CVAE payload (in the registry study)."""
METRIC_NAME = "eval_reward"
"""The study's objective as optuna-dashboard names it."""


def _md(value: object) -> str:
    """A value for a Markdown table cell (pipes and newlines would break the row)."""
    return str(value).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ").replace("`", "'")


def _num(value: object, fmt: str = ".3f") -> str:
    return format(value, fmt) if isinstance(value, (int, float)) and not isinstance(value, bool) else "–"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def annotate_study(study: optuna.Study, *, storage_url: str, top_k: int = 5) -> str:
    """Make the study readable in optuna-dashboard; returns the note's Markdown.

    * the objective is named ``eval_reward`` (``study.set_metric_names``);
    * every finished trial with a ``cvae_key`` gets ``cvae_artifact_id`` (the registry row's
      artifact id, which the dashboard shows next to its ``policy_artifact_id``);
    * a study note (``optuna_dashboard.save_note``): trials by state, the compute ledger's
      totals (CVAE trainings vs reuses, seconds saved, cost vs coupled PLAS), and tuning vs
      test score of the top ``top_k`` trials.
    """
    import optuna_dashboard

    from autorl.study._ledger import compute_report

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.set_metric_names([METRIC_NAME])
    trials = fresh_trials(study)
    keys = {str(t.user_attrs["cvae_key"]) for t in trials if isinstance(t.user_attrs.get("cvae_key"), str)}
    ids: dict[str, str | None] = {}
    if keys:
        with CVAERegistry(storage=storage_url, artifacts=None) as registry:
            for key in keys:
                try:
                    ids[key] = registry.show(key).artifact_id
                except AutorlError:
                    ids[key] = None
    for t in trials:
        used = t.user_attrs.get("cvae_key")
        cvae_aid = ids.get(used) if isinstance(used, str) else None
        if t.state.is_finished() and cvae_aid is not None and t.user_attrs.get(CVAE_ARTIFACT_ATTR) != cvae_aid:
            write_finished_trial_attr(study, t, CVAE_ARTIFACT_ATTR, cvae_aid)
    note = _study_note(study, trials, compute_report(storage_url, study.study_name).totals, top_k)
    optuna_dashboard.save_note(study, note)
    return note


def _study_note(study: optuna.Study, trials: list[FrozenTrial], totals: dict[str, Any], top_k: int) -> str:
    by = {s: sum(1 for t in trials if t.state == s) for s in TrialState}
    ratio = totals.get("cost_ratio_vs_coupled")
    parts = [
        f"## autorl study {_md(study.study_name)}",
        "",
        f"Objective **{METRIC_NAME}**: mean evaluation reward on the tuning seeds (per-seed means, Appendix A.3). "
        f"Trials: {by[TrialState.COMPLETE]} complete, {by[TrialState.PRUNED]} pruned, {by[TrialState.FAIL]} failed.",
        "",
        "### Compute",
        "",
        _table(
            ("", ""),
            [
                (
                    "seconds: this study vs the same trials as stock PLAS",
                    f"{_num(totals.get('actual_seconds'), '.1f')} vs {_num(totals.get('coupled_equivalent_seconds'), '.1f')}",
                ),
                ("cost ratio vs stock PLAS", _num(ratio)),
                ("CVAE trainings / reuses", f"{totals.get('cvae_trainings', 0)} / {totals.get('cvae_reuses', 0)}"),
                ("distinct CVAE keys", str(totals.get("distinct_cvae_keys", 0))),
                (
                    "CVAE seconds trained / not retrained (reused)",
                    f"{_num(totals.get('cvae_seconds_trained'), '.1f')} / {_num(totals.get('cvae_seconds_saved'), '.1f')}",
                ),
            ],
        ),
        "",
        f"### Top {top_k} trials: tuning vs held-out test seeds",
        "",
    ]
    rows = []
    for t in top_trials(study, top_k):
        a = t.user_attrs
        test = a.get("test_reward_mean")
        gap = float(test) - float(t.value) if isinstance(test, (int, float)) and t.value is not None else None
        rows.append(
            (
                str(t.number),
                _num(t.value),
                f"{_num(test)} ± {_num(a.get('test_reward_std'))}" if test is not None else "not tested",
                _num(gap, "+.3f"),
                _num(a.get("test_success_rate"), ".2f"),
                _md(str(a.get("cvae_key", "–"))[:12]),
                _md(a.get(POLICY_ARTIFACT_ATTR, "–") if kept_policy_id(t) else a.get(POLICY_REMOVED_ATTR, "not kept")),
            )
        )
    header = ("trial", "tuning reward", "test reward", "gap", "test success", "CVAE", "policy artifact")
    parts.append(_table(header, rows) if rows else "No COMPLETE trial yet.")
    summary = summarize_tests(study)
    chosen = next((r for r in summary.rows if r.trial == summary.best_on_tuning), None)
    if chosen is not None:
        parts += [
            "",
            f"Test score of the tuning-chosen trial: **trial {chosen.trial}**, {chosen.test_reward_mean:.3f} "
            f"(tuning {chosen.tuning_value:.3f}).",
        ]
    return "\n".join(parts) + "\n"


def annotate_registry(storage_url: str, artifacts: ArtifactStore | str | os.PathLike[str] | None = None) -> str | None:
    """A note on the registry study (``autorl-cvae-registry``) saying what it holds, with a
    table of its CVAEs (key, task, data key, status, steps, stop reason, final loss, users).

    Returns the note's Markdown, or None when the storage has no registry study yet.
    """
    import optuna_dashboard

    from autorl._optuna_compat import open_optuna_storage
    from autorl.latent import REGISTRY_STUDY

    storage = open_optuna_storage(storage_url)
    try:
        registry_study = optuna.load_study(study_name=REGISTRY_STUDY, storage=storage)
    except KeyError:
        return None
    with CVAERegistry(storage=storage_url, artifacts=artifacts) as registry:
        entries = registry.list()
    rows = []
    for e in entries:
        users = sorted({u.consumer for u in e.uses})
        shown = ", ".join(_md(u) for u in users[:5]) + (f" (+{len(users) - 5})" if len(users) > 5 else "")
        rows.append(
            (
                f"`{e.key[:12]}`",
                _md(e.task or "–"),
                _md((e.source_key or "–")[:12]),
                _md(e.status),
                _num(e.steps, "d"),
                _md(e.stop_reason or "–"),
                _num(e.final_recon_loss, ".4g"),
                f"{len(e.uses)} ({e.reuses} reuses)",
                shown or "–",
            )
        )
    note = (
        "\n".join(
            [
                "## autorl CVAE registry",
                "",
                "This study holds no trials. Each of its artifacts is one trained CVAE (d3rlpy's VAE encoder and "
                "decoder weights plus its training record), stored once under its content-addressed key (the sha256 "
                "of its data, architecture and training settings) and reused frozen by every trial and run that "
                "asks for the same key. The rows live in the `autorl_cvae_artifacts` table; "
                "`autorl registry list|show|gc` manages them.",
                "",
                _table(
                    (
                        "key",
                        "task",
                        "data (source key)",
                        "status",
                        "steps",
                        "stop reason",
                        "final recon loss",
                        "uses",
                        "users",
                    ),
                    rows,
                )
                if rows
                else "No CVAE yet.",
            ]
        )
        + "\n"
    )
    optuna_dashboard.save_note(registry_study, note)
    return note
