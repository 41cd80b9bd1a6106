"""The run layer: one run of Algorithm 2 end to end, from a frozen :class:`RunSpec`.

``study`` (Optuna decides which runs) and ``reproduce`` (the paper's fixed grid) both execute
runs through :func:`run` and nothing else, so there is one copy of
distil → registry → PLAS → evaluations.

* :class:`RunSpec`, :class:`DatasetRef`, :class:`CollectConfig` — what a run is (the stages'
  own configs, nothing re-described);
* :func:`run` → :class:`RunRecord` (with :class:`CVAEUse`) — execute it and account for it;
* :class:`BatchedRunner` — the second way to execute runs: K decoupled runs trained together
  (continuous batching on one :class:`~autorl.policy.BatchedPLAS`, DESIGN.md §7);
* :func:`ensure_dataset`, :class:`DatasetCache` — D_full, collected once, loaded once per process.
"""

from __future__ import annotations

from autorl.run._batched import BatchedRunner
from autorl.run._run import CVAEUse, DatasetCache, RunRecord, ensure_dataset, prepare_cvae, run
from autorl.run._spec import CollectConfig, DatasetRef, RunSpec

__all__ = [
    "BatchedRunner",
    "CVAEUse",
    "CollectConfig",
    "DatasetCache",
    "DatasetRef",
    "RunRecord",
    "RunSpec",
    "ensure_dataset",
    "prepare_cvae",
    "run",
]
