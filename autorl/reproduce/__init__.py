"""The paper's reproduction: the five configurations of Section 4.3 as a fixed grid of runs.

A stage beside :mod:`autorl.study` on top of the run layer: where a study lets Optuna decide
which runs to execute, the reproduction executes a fixed grid (configuration × training seed),
each through :func:`autorl.run.run`.

* :func:`load_reproduce_spec` / :func:`parse_reproduce_spec` — YAML → :class:`ReproduceSpec`;
* :func:`plan_reproduction` — the grid at one scale (:class:`ReproducePlan`, pure);
* :func:`reproduce` — run (or resume) it → :class:`ReproduceResult` and ``results.json``;
* :func:`summarize_runs` — the table's rows (:class:`ConfigurationSummary`).

Tables (CSV, Markdown) and Figures 2–5 are rendered by :mod:`autorl.report`.
"""

from __future__ import annotations

from autorl.reproduce._plan import ConfigurationPlan, ReproducePlan, plan_reproduction
from autorl.reproduce._reproduce import reproduce, results_dir_name, with_runs
from autorl.reproduce._results import (
    MANN_WHITNEY_SCOPE,
    RESULTS_SCHEMA,
    WELCH_SCOPE,
    ConfigurationSummary,
    ReproduceResult,
    recon_tail_steps,
    run_correlations,
    summarize_runs,
    write_results_json,
)
from autorl.reproduce._runs import RunResult, pending_runs, read_run, run_key, run_path, write_run
from autorl.reproduce._spec import (
    BASELINE,
    CONFIGURATION_NAMES,
    CONSERVATIVE,
    FIXED,
    PAPER_TOTAL_STEPS,
    PROPORTIONAL,
    SCALES,
    ReproduceSpec,
    adaptive_name,
    load_reproduce_spec,
    parse_reproduce_spec,
    parse_window_scale,
    scaled_window,
    window_factor,
    window_label,
)

__all__ = [
    "BASELINE",
    "CONFIGURATION_NAMES",
    "CONSERVATIVE",
    "FIXED",
    "MANN_WHITNEY_SCOPE",
    "PAPER_TOTAL_STEPS",
    "PROPORTIONAL",
    "RESULTS_SCHEMA",
    "SCALES",
    "WELCH_SCOPE",
    "ConfigurationPlan",
    "ConfigurationSummary",
    "ReproducePlan",
    "ReproduceResult",
    "ReproduceSpec",
    "RunResult",
    "adaptive_name",
    "load_reproduce_spec",
    "parse_reproduce_spec",
    "parse_window_scale",
    "pending_runs",
    "plan_reproduction",
    "read_run",
    "recon_tail_steps",
    "reproduce",
    "results_dir_name",
    "run_correlations",
    "run_key",
    "run_path",
    "scaled_window",
    "summarize_runs",
    "window_factor",
    "window_label",
    "with_runs",
    "write_results_json",
    "write_run",
]
