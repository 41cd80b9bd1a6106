"""autorl: AutoRL hyperparameter optimisation for offline RL in a latent action space.

PLAS with a decoupled, adaptively pre-trained CVAE (the PLASDecoupledCVAE paper): each latent
space is trained once by a registry and reused frozen by many Optuna policy/critic trials.

The public API is imported lazily so that ``autorl --help`` does not pay for torch.
"""

from __future__ import annotations

import importlib
import os as _os
from typing import Any

from autorl._quiet import quiet as _quiet

# OpenMP threads sleep between parallel regions instead of spinning, unless the user chose
# otherwise. A worker runs as many torch threads as it has usable cores (``budget.threads:
# auto``); with libgomp's default spin-wait, every op then waits for the thread that a busy
# neighbouring process has taken the core from: measured 80x slower (23.7 ms against 0.30 ms for
# a 100 x 256 by 256 x 256 matmul on 2 threads, one core busy), 0.38 ms with PASSIVE. It must be
# set before torch loads its OpenMP runtime, so it is done here, before any autorl module imports
# torch (it has no effect in a process that imported torch before autorl).
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# Every process that imports autorl drops two third-party start-up banners before d3rlpy or
# gymnasium-robotics can print them: the CLI, each benchmark, the Python API, and the
# spawn/forkserver children of all of these (which re-import their parent's modules first).
_quiet()

__version__ = "0.1.0"

# name -> submodule that defines it; resolved on first attribute access (PEP 562)
_LAZY: dict[str, str] = {
    "OfflineDataset": "autorl.data",
    "load_dataset": "autorl.data",
    "save_dataset": "autorl.data",
    "resolve_task": "autorl.data",
    "collect_dataset": "autorl.data",
    "scripted_behaviours": "autorl.data",
    "DistillConfig": "autorl.distill",
    "distill_dataset": "autorl.distill",
    "CVAEConfig": "autorl.latent",
    "CVAERegistry": "autorl.latent",
    "fit_cvae": "autorl.latent",
    "PolicyConfig": "autorl.policy",
    "EvaluationConfig": "autorl.policy",
    "train_policy": "autorl.policy",
    "evaluate_policy": "autorl.policy",
    "StudySpec": "autorl.study",
    "Objective": "autorl.study",
    "load_spec": "autorl.study",
    "optimize": "autorl.study",
    "compute_report": "autorl.study",
    "RunSpec": "autorl.run",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'autorl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
