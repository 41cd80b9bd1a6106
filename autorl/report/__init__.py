"""The report stage: pure "info" builders, then plotly figures (the paper's figures 2–5)."""

from __future__ import annotations

from autorl.report._k_sensitivity import KSensitivityInfo, KSensitivitySeries, k_sensitivity_info, plot_k_sensitivity

__all__ = [
    "KSensitivityInfo",
    "KSensitivitySeries",
    "k_sensitivity_info",
    "plot_k_sensitivity",
]
