"""The report stage: pure "info" builders, then plotly figures (the paper's figures 2–5, study
reports with held-out test scores and retraining intervals); every HTML file opens offline."""

from __future__ import annotations

from autorl.report._heldout import (
    HeldoutInfo,
    HeldoutPoint,
    RetrainInfo,
    RetrainInterval,
    heldout_figures,
    heldout_info,
    plot_heldout,
    plot_retrain,
    retrain_info,
    retrain_info_from_trials,
    write_retrain_figure,
)
from autorl.report._html import figures_to_html
from autorl.report._k_sensitivity import KSensitivityInfo, KSensitivitySeries, k_sensitivity_info, plot_k_sensitivity
from autorl.report._loss import LossCurveLine, LossCurvesInfo, loss_curves_info, plot_loss_curves
from autorl.report._paper import (
    PlateauInfo,
    PlateauSeries,
    RewardBar,
    RewardInfo,
    cvae_loss_info,
    paper_figures,
    plateau_info,
    plot_plateau,
    plot_results_table,
    plot_rewards,
    reward_info,
    write_paper_figures,
)
from autorl.report._png import png_unavailable, write_pngs
from autorl.report._study import (
    ComputeSavedInfo,
    compute_saved_info,
    plot_compute_saved,
    serve_dashboard,
    write_study_report,
)
from autorl.report._tables import results_csv, results_markdown, write_results_tables

__all__ = [
    "ComputeSavedInfo",
    "HeldoutInfo",
    "HeldoutPoint",
    "KSensitivityInfo",
    "KSensitivitySeries",
    "LossCurveLine",
    "LossCurvesInfo",
    "PlateauInfo",
    "PlateauSeries",
    "RetrainInfo",
    "RetrainInterval",
    "RewardBar",
    "RewardInfo",
    "compute_saved_info",
    "cvae_loss_info",
    "figures_to_html",
    "heldout_figures",
    "heldout_info",
    "k_sensitivity_info",
    "loss_curves_info",
    "paper_figures",
    "plateau_info",
    "plot_compute_saved",
    "plot_heldout",
    "plot_k_sensitivity",
    "plot_loss_curves",
    "plot_plateau",
    "plot_results_table",
    "plot_retrain",
    "plot_rewards",
    "png_unavailable",
    "results_csv",
    "results_markdown",
    "retrain_info",
    "retrain_info_from_trials",
    "reward_info",
    "serve_dashboard",
    "write_paper_figures",
    "write_pngs",
    "write_results_tables",
    "write_retrain_figure",
    "write_study_report",
]
