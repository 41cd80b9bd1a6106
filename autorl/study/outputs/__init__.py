"""What a study leaves behind (DESIGN.md §8): kept policies, held-out tests, export, retraining, notes.

The outputs layer of :mod:`autorl.study`: it stands on the spec layer (``_spec``, ``_trials``,
``_ledger``) and is reached from the runner and the CLI only through the names below.

* :mod:`._keep`: a COMPLETE trial's policy as an Optuna artifact of the trial, top-k pruning, and
  why a study has no COMPLETE trial;
* :mod:`._heldout`: the top trials re-evaluated on held-out test seeds, tuning vs test summary;
* :mod:`._export`: policy ``.d3`` + CVAE + model card;
* :mod:`._retrain`: a trial's configuration rerun with fresh training seeds;
* :mod:`._notes`: optuna-dashboard notes of the study and of the CVAE registry.
"""

from __future__ import annotations

from autorl.study.outputs._export import export_trial, rebuild_run_spec
from autorl.study.outputs._heldout import (
    TestResult,
    TestRow,
    TestSummary,
    default_test_seeds,
    evaluate_kept_policy,
    evaluate_on_seeds,
    summarize_tests,
    test_trials,
)
from autorl.study.outputs._keep import (
    FAIL_REASON_ATTR,
    POLICY_ARTIFACT_ATTR,
    POLICY_CONFIG_ATTR,
    POLICY_IDS_ATTR,
    POLICY_MEMBER_ATTR,
    POLICY_REMOVED_ATTR,
    SEEDS_ATTR,
    KeepPolicies,
    PolicyPruner,
    failure_cause,
    fresh_trials,
    keep_policy,
    keep_seed_policies,
    load_kept_policy,
    no_complete_reason,
    prune_policies,
    removed_policies_line,
    seed_policy_ids,
    top_trials,
)
from autorl.study.outputs._notes import annotate_registry, annotate_study
from autorl.study.outputs._retrain import RetrainResult, RetrainRun, retrain_trial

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
    "RetrainResult",
    "RetrainRun",
    "TestResult",
    "TestRow",
    "TestSummary",
    "annotate_registry",
    "annotate_study",
    "default_test_seeds",
    "evaluate_kept_policy",
    "evaluate_on_seeds",
    "export_trial",
    "failure_cause",
    "fresh_trials",
    "keep_policy",
    "keep_seed_policies",
    "load_kept_policy",
    "no_complete_reason",
    "prune_policies",
    "rebuild_run_spec",
    "removed_policies_line",
    "retrain_trial",
    "seed_policy_ids",
    "summarize_tests",
    "test_trials",
    "top_trials",
]
