"""Re-exports of what a study leaves behind, for importers not yet moved to the modules that own it.

The code lives in :mod:`autorl.study._keep` (kept policies and the shared trial readers),
:mod:`autorl.study._heldout` (held-out test seeds), :mod:`autorl.study._export` (export and
rebuilding a trial's run), :mod:`autorl.study._retrain` (retraining) and
:mod:`autorl.study._notes` (dashboard notes). Import from those; this module goes once nothing
imports it.
"""

from __future__ import annotations

from autorl.study._export import RETRAIN_ATTRS, export_trial, rebuild_run_spec
from autorl.study._heldout import (
    TEST_ATTRS,
    TestResult,
    TestRow,
    TestSummary,
    default_test_seeds,
    evaluate_on_seeds,
    spec_test_seeds,
    summarize_tests,
    test_trials,
    tuning_evaluation,
    validate_test_seeds,
)
from autorl.study._keep import (
    POLICY_ARTIFACT_ATTR,
    POLICY_CONFIG_ATTR,
    POLICY_REMOVED_ATTR,
    KeepPolicies,
    PolicyPruner,
    fresh_trials,
    keep_policy,
    load_kept_policy,
    prune_policies,
    top_trials,
)
from autorl.study._notes import CVAE_ARTIFACT_ATTR, METRIC_NAME, annotate_registry, annotate_study
from autorl.study._retrain import RetrainResult, RetrainRun, retrain_trial

__all__ = [
    "CVAE_ARTIFACT_ATTR",
    "METRIC_NAME",
    "POLICY_ARTIFACT_ATTR",
    "POLICY_CONFIG_ATTR",
    "POLICY_REMOVED_ATTR",
    "RETRAIN_ATTRS",
    "TEST_ATTRS",
    "KeepPolicies",
    "PolicyPruner",
    "RetrainResult",
    "RetrainRun",
    "TestResult",
    "TestRow",
    "TestSummary",
    "annotate_registry",
    "annotate_study",
    "default_test_seeds",
    "evaluate_on_seeds",
    "export_trial",
    "fresh_trials",
    "keep_policy",
    "load_kept_policy",
    "prune_policies",
    "rebuild_run_spec",
    "retrain_trial",
    "spec_test_seeds",
    "summarize_tests",
    "test_trials",
    "top_trials",
    "tuning_evaluation",
    "validate_test_seeds",
]
