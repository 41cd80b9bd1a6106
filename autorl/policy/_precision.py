"""Which arithmetic a batch computes in (:func:`resolve_precision`), and the reference timing of
stock d3rlpy PLAS that the ledger prices a batched member with (:func:`measure_policy_step_seconds`).

Both answer "what does this machine do": the first probes the hardware (AMX, AVX-512-BF16, a CUDA
GPU with bf16), the second times the single-trial path here, now. They sit beside
:class:`~autorl.policy.BatchedPLAS` (:mod:`autorl.policy._batched`), which they serve, not inside it.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Literal

import numpy as np

from autorl.errors import TrainingError

if TYPE_CHECKING:
    from autorl.data import OfflineDataset
    from autorl.latent import CVAEArtifact
    from autorl.policy._config import PolicyConfig

__all__ = ["Precision", "PrecisionChoice", "measure_policy_step_seconds", "resolve_precision"]

Precision = Literal["fp32", "bf16"]
"""The arithmetic a batch computes in."""
PrecisionChoice = Literal["auto", "fp32", "bf16"]
"""What a spec or caller may ask for: ``auto`` picks :func:`resolve_precision`'s answer."""


def _cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bf16 matmuls in hardware: AMX tiles or AVX-512-BF16."""
    import torch

    probes = [getattr(torch.cpu, n, None) for n in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    if all(callable(p) for p in probes):
        return any(bool(p()) for p in probes)  # type: ignore[misc]
    try:  # older torch: the kernel's CPU flags
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: str = "cpu") -> Precision:
    """The concrete arithmetic for ``precision`` on ``device``.

    ``fp32`` and ``bf16`` stay as asked. ``auto`` gives bf16 where the hardware computes bfloat16
    matmuls natively: a CUDA device that supports bf16, or a CPU with AMX tiles or AVX-512-BF16
    (benchmarks/batched.py, K = 16: 1.5–1.8× the fp32 policy steps/s with AMX, 2.4× on an AMD
    EPYC with AVX-512-BF16 and no AMX). Everywhere else it gives fp32: on an AVX2-only CPU,
    oneDNN emulates bf16 and ran 15× *slower* than fp32, and fp32 is what equivalence with
    d3rlpy is defined in.
    """
    if precision not in ("auto", "fp32", "bf16"):
        raise TrainingError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    if precision != "auto":
        return precision  # type: ignore[return-value]
    import torch

    dev = torch.device(device)
    if dev.type == "cuda":
        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    if dev.type == "cpu":
        return "bf16" if _cpu_has_native_bf16() else "fp32"
    return "fp32"


def measure_policy_step_seconds(
    dataset: OfflineDataset,
    config: PolicyConfig,
    artifact: CVAEArtifact,
    *,
    steps: int = 100,
    warmup: int = 5,
    seed: int = 0,
) -> float:
    """Seconds per policy step of stock d3rlpy PLAS (one trial at a time) here, now.

    A batched member's policy seconds are its share of the batch's; the study ledger prices what
    the same trial would have cost as stock PLAS with this rate. It times a throwaway coupled
    learner with no warm-up (stock PLAS's policy phase) built with ``artifact``'s network,
    sampling included as in :func:`~autorl.policy.train_policy`'s policy seconds: ``warmup``
    untimed steps, then ``steps`` timed ones (about a second). On FetchReach here it gives about
    9 ms per step where a coupled study's trials measured 10.0 (the short measurement runs warm
    in cache); see ``dashboards/results/search-FetchReachDense/``.
    """
    from autorl.policy._config import CoupledCVAEConfig
    from autorl.policy._d3rlpy import TransitionSampler, build_coupled

    arch = artifact.architecture
    learner = build_coupled(
        config,
        CoupledCVAEConfig(hidden_units=arch.hidden_units, activation=arch.activation, warmup_steps=0),
        observation_size=dataset.observations.shape[1],
        action_size=dataset.actions.shape[1],
        total_steps=warmup + steps,
        seed=seed,
    )
    sampler = TransitionSampler(dataset, batch_size=config.batch_size, rng=np.random.default_rng(seed))
    for _ in range(warmup):
        learner.update(sampler.sample())
    t = time.perf_counter()
    for _ in range(steps):
        learner.update(sampler.sample())
    return (time.perf_counter() - t) / steps
