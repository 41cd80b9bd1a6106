"""Study reports: pure "info" builders, then plotly figures (Optuna's visualization split).

* :func:`compute_saved_info` / :func:`plot_compute_saved` — cumulative actual vs
  coupled-equivalent seconds and CVAE seconds saved, over trials (from the ledger);
* :func:`autorl.report.loss_curves_info` / :func:`autorl.report.plot_loss_curves` — the
  reconstruction-loss curves of the study's CVAE artifacts (the same plot as the paper's
  Figure 3, from :meth:`autorl.latent.CVAEArtifact.loss_curve`);
* :func:`write_study_report` — one self-contained HTML page (plotly.js inlined once: opens
  offline): optimisation history, parameter importances, compute saved, CVAE curves, and where
  the trials hold them tuning vs held-out test scores and retraining intervals
  (:mod:`autorl.report._heldout`);
* :func:`serve_dashboard` — optuna-dashboard on the study storage with the artifact store.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from autorl._fs import atomic_write_text
from autorl._optuna_compat import open_optuna_storage
from autorl._redact import redact_url
from autorl.latent import CVAEArtifact, CVAERegistry
from autorl.report._heldout import heldout_figures
from autorl.report._html import escape_text, figures_to_html
from autorl.report._loss import loss_curves_info, plot_loss_curves
from autorl.study import ComputeReport, compute_report

__all__ = [
    "ComputeSavedInfo",
    "compute_saved_info",
    "plot_compute_saved",
    "serve_dashboard",
    "write_study_report",
]


@dataclass(frozen=True, kw_only=True)
class ComputeSavedInfo:
    """Cumulative compute over the study's trials, in trial order."""

    trial_numbers: list[int]
    actual_seconds: list[float]
    coupled_equivalent_seconds: list[float]
    cvae_seconds_saved: list[float]
    reused: list[bool]


def compute_saved_info(report: ComputeReport) -> ComputeSavedInfo:
    rows = sorted(report.trials, key=lambda r: r.trial_number)
    return ComputeSavedInfo(
        trial_numbers=[r.trial_number for r in rows],
        actual_seconds=np.cumsum([r.actual_seconds for r in rows]).tolist(),
        coupled_equivalent_seconds=np.cumsum([r.coupled_equivalent_seconds for r in rows]).tolist(),
        cvae_seconds_saved=np.cumsum([r.cvae_seconds_saved for r in rows]).tolist(),
        reused=[r.cvae_reused for r in rows],
    )


def plot_compute_saved(info: ComputeSavedInfo) -> Any:
    import plotly.graph_objects as go

    fig = go.Figure()
    x = info.trial_numbers
    fig.add_trace(go.Scatter(x=x, y=info.coupled_equivalent_seconds, name="coupled PLAS (50% warm-up per trial)"))
    fig.add_trace(go.Scatter(x=x, y=info.actual_seconds, name="autorl (registry)"))
    fig.add_trace(go.Scatter(x=x, y=info.cvae_seconds_saved, name="CVAE seconds saved by reuse", line={"dash": "dot"}))
    fig.update_layout(title="Compute over trials (cumulative)", xaxis_title="trial", yaxis_title="seconds")
    return fig


def write_study_report(
    *, study_name: str, storage: str, artifacts: str | os.PathLike[str], out: str | os.PathLike[str]
) -> Path:
    """Write the study's HTML report atomically; returns its path."""
    import optuna
    from optuna.trial import TrialState

    from autorl.errors import AutorlError

    try:
        study = optuna.load_study(study_name=study_name, storage=open_optuna_storage(storage))
    except KeyError:
        raise AutorlError(f"no study {study_name!r} in {redact_url(storage)}") from None
    figures: list[tuple[str, Any]] = [
        ("Optimisation history", optuna.visualization.plot_optimization_history(study)),
        ("Intermediate values (pruning)", optuna.visualization.plot_intermediate_values(study)),
    ]
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if len(complete) >= 2 and any(t.params for t in complete):
        try:
            figures.append(("Parameter importances", optuna.visualization.plot_param_importances(study)))
        except (ValueError, RuntimeError) as exc:  # e.g. every trial had the same params
            figures.append(("Parameter importances", _note_figure(f"not computable: {exc}")))
    report = compute_report(storage, study_name)
    figures.append(("Compute saved", plot_compute_saved(compute_saved_info(report))))
    keys = sorted({r.cvae_key for r in report.trials})
    if keys:
        arts: dict[str, CVAEArtifact] = {}
        with CVAERegistry(storage=storage, artifacts=artifacts) as registry:
            for key in keys:
                try:
                    arts[key[:10]] = registry.load(key)
                except AutorlError:
                    continue
        figures.append(("CVAE loss curves of this study's artifacts", plot_loss_curves(loss_curves_info(arts))))
    figures += heldout_figures(study)
    path = Path(out)
    atomic_write_text(path, figures_to_html(figures, title=f"autorl study {study_name}"))
    return path


def _note_figure(text: str) -> Any:
    import plotly.graph_objects as go

    fig = go.Figure()
    fig.add_annotation(text=escape_text(text), showarrow=False, x=0.5, y=0.5, xref="paper", yref="paper")
    return fig


def serve_dashboard(
    *, storage: str, artifacts: str | os.PathLike[str], host: str = "127.0.0.1", port: int = 8080
) -> None:
    """Run optuna-dashboard (blocking) with the CVAE artifact store attached."""
    import optuna_dashboard
    from optuna.artifacts import FileSystemArtifactStore

    root = Path(artifacts)
    root.mkdir(parents=True, exist_ok=True)
    optuna_dashboard.run_server(
        open_optuna_storage(storage), host=host, port=port, artifact_store=FileSystemArtifactStore(str(root))
    )
