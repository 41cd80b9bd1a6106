"""The report stage: pure "info" builders, then plotly figures (the paper's figures 2–5)."""

from __future__ import annotations

from autorl.report._k_sensitivity import KSensitivityInfo, KSensitivitySeries, k_sensitivity_info, plot_k_sensitivity
from autorl.report._paper import (
    CVAELossCurve,
    CVAELossInfo,
    PlateauInfo,
    PlateauSeries,
    RewardBar,
    RewardInfo,
    cvae_loss_info,
    paper_figures,
    plateau_info,
    plot_cvae_loss,
    plot_plateau,
    plot_results_table,
    plot_rewards,
    reward_info,
    write_paper_figures,
)

__all__ = [
    "CVAELossCurve",
    "CVAELossInfo",
    "KSensitivityInfo",
    "KSensitivitySeries",
    "PlateauInfo",
    "PlateauSeries",
    "RewardBar",
    "RewardInfo",
    "cvae_loss_info",
    "k_sensitivity_info",
    "paper_figures",
    "plateau_info",
    "plot_cvae_loss",
    "plot_k_sensitivity",
    "plot_plateau",
    "plot_results_table",
    "plot_rewards",
    "reward_info",
    "write_paper_figures",
]
