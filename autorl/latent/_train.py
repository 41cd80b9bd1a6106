"""Stage 1 of Algorithm 2: adaptive (or fixed-step) CVAE pre-training.

:func:`fit_cvae` builds d3rlpy's own VAE encoder/decoder (via :mod:`autorl.latent._d3rlpy`),
trains them on the (distilled) dataset with the imitator optimiser, and stops on a
reconstruction-loss plateau (:class:`PlateauDetector`), at ``max_steps``, or after exactly
``fixed_steps`` updates. It returns a :class:`CVAEArtifact`; storing and sharing it is the
registry's job.

Determinism: weight initialisation and the reparameterisation noise use torch's RNG, forked
and seeded with ``config.seed`` (the caller's global RNG state is left untouched); batches are
drawn by a private ``np.random.default_rng(config.seed)``; torch runs on ``num_threads``
threads (1 by default). On CPU the same config and data give bit-identical weights.
"""

from __future__ import annotations

import math
import platform
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from typing import Any

import numpy as np

from autorl import __version__
from autorl.data import OfflineDataset
from autorl.errors import NonFiniteLossError
from autorl.latent._artifact import CVAEArtifact
from autorl.latent._config import CVAEConfig
from autorl.latent._key import architecture_for, cvae_key, dataset_fingerprint
from autorl.latent._plateau import PlateauCheck, PlateauDetector

__all__ = ["METADATA_SCHEMA_VERSION", "StepCallback", "fit_cvae"]

METADATA_SCHEMA_VERSION = 1
"""Version of the artifact metadata layout written by :func:`fit_cvae`."""

HISTORY_POINTS = 2_000
"""At most this many points of loss history go into the JSON metadata (block means); the
payload keeps every update's loss as float32 tensors."""

StepCallback = Callable[[int, float], None]
"""Called after every update with (step, reconstruction loss); may raise to abort training."""


def _block_means(values: np.ndarray[Any, Any], points: int) -> tuple[int, list[float]]:
    n = int(values.shape[0])
    if n == 0:
        return 1, []
    every = max(1, math.ceil(n / points))
    means = [float(np.mean(values[i : i + every], dtype=np.float64)) for i in range(0, n, every)]
    return every, means


def _versions() -> dict[str, str]:
    import torch

    from autorl.latent._d3rlpy import d3rlpy_version

    return {
        "autorl": __version__,
        "torch": str(torch.__version__),
        "d3rlpy": d3rlpy_version(),
        "numpy": str(np.__version__),
        "python": platform.python_version(),
    }


def _check_line(check: PlateauCheck, patience: int) -> str:
    return (
        f"plateau check @ {check.step}: μ_prev={check.mu_prev:.6g} μ_curr={check.mu_curr:.6g} "
        f"Δ={check.delta:+.2%} c={check.counter}/{patience}"
    )


def fit_cvae(
    dataset: OfflineDataset,
    config: CVAEConfig,
    *,
    progress: bool = True,
    source_key: str | None = None,
    num_threads: int | None = 1,
    callback: StepCallback | None = None,
) -> CVAEArtifact:
    """Pre-train a CVAE on ``dataset`` (Algorithm 2, lines 1–14).

    Each update samples a batch uniformly from ``dataset`` (line 3), takes one optimiser step
    on ``mse + β·KL`` and appends the reconstruction loss to the history (line 4); the
    plateau rule (lines 5–10) stops adaptive runs; the weights are returned frozen (line 14).

    Args:
        dataset: The (distilled) training data, D′ of Algorithm 2.
        config: Pre-training settings.
        progress: Show a progress bar on stderr (steps, losses, Δ at each check).
        source_key: Identify the data by this key in the artifact key (see :func:`cvae_key`).
        num_threads: ``torch.set_num_threads`` during training (restored after); None leaves
            it alone.
        callback: Called after every update as ``callback(step, recon_loss)``.

    Returns:
        The trained artifact, with metadata: steps, seconds, loss history, plateau checks,
        stop reason, final losses and versions.

    Raises:
        NonFiniteLossError: a loss became NaN or infinite (the message names the step).

    Example:
        >>> from autorl.data import make_synthetic_dataset
        >>> art = fit_cvae(make_synthetic_dataset(n_episodes=2), CVAEConfig(fixed_steps=5, hidden_units=(8,)),
        ...                progress=False)
        >>> art.steps, art.stop_reason
        (5, 'fixed')
    """
    import torch

    from autorl.latent._d3rlpy import build_vae, d3rlpy_version, make_vae_optimizer, vae_losses

    d3rlpy_version()  # import d3rlpy now, so its import time is not counted as training time
    dataset.validate()
    key = cvae_key(config, dataset, source_key=source_key)
    arch = architecture_for(
        config, observation_size=dataset.observations.shape[1], action_size=dataset.actions.shape[1]
    )
    limit = config.step_limit
    n = dataset.n_transitions
    detector = PlateauDetector(delta=config.delta, window=config.window, patience=config.patience)
    recon_hist = np.empty(limit, dtype=np.float32)
    kl_hist = np.empty(limit, dtype=np.float32)
    rng = np.random.default_rng(config.seed)
    device = torch.device(config.device)
    fork_devices: list[int] = [device.index or 0] if device.type == "cuda" else []

    started = time.perf_counter()
    saved_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        with torch.random.fork_rng(devices=fork_devices):
            torch.manual_seed(config.seed)
            encoder, decoder = build_vae(arch, device=str(device))
            optim = make_vae_optimizer(config, encoder, decoder)
            encoder.train()
            decoder.train()
            obs_t = torch.as_tensor(dataset.observations, dtype=torch.float32, device=device)
            act_t = torch.as_tensor(dataset.actions, dtype=torch.float32, device=device)
            steps = 0
            stop_reason = "fixed" if config.mode == "fixed" else "max_steps"
            from tqdm.auto import tqdm

            with tqdm(
                total=limit,
                desc=f"cvae {key[:8]}",
                unit="step",
                disable=not progress,
                file=sys.stderr,
                mininterval=0.5,
                dynamic_ncols=True,
            ) as bar:
                n_checks = 0
                for step in range(1, limit + 1):
                    idx = torch.from_numpy(rng.integers(0, n, size=config.batch_size)).to(device)
                    optim.zero_grad()
                    loss, recon, kl = vae_losses(encoder, decoder, obs_t[idx], act_t[idx], float(config.beta))
                    loss.backward()  # type: ignore[no-untyped-call]
                    optim.step()
                    r = float(recon.detach())
                    k = float(kl.detach())
                    if not (math.isfinite(r) and math.isfinite(k)):
                        raise NonFiniteLossError(
                            f"CVAE loss became non-finite at step {step} (recon={r}, kl={k}); "
                            "lower learning_rate or check the dataset for extreme values"
                        )
                    recon_hist[step - 1] = r
                    kl_hist[step - 1] = k
                    steps = step
                    stop = detector.update(r)
                    if len(detector.checks) != n_checks:
                        n_checks = len(detector.checks)
                        last = detector.checks[-1]
                        if progress:
                            bar.write(_check_line(last, config.patience), file=sys.stderr)
                    if callback is not None:
                        callback(step, r)
                    if progress and (step % 100 == 0 or step == limit):
                        last_check = detector.last_check
                        bar.set_postfix(
                            recon=f"{r:.4g}",
                            kl=f"{k:.3g}",
                            delta="-" if last_check is None else f"{last_check.delta:+.2%}",
                            c=f"{detector.counter}/{config.patience}",
                            refresh=False,
                        )
                        bar.update(step - bar.n)
                    if stop and config.mode == "adaptive":
                        stop_reason = "plateau"
                        break
                bar.update(steps - bar.n)
            encoder.eval()
            decoder.eval()
            encoder_state = {k: v.detach().cpu().clone() for k, v in encoder.state_dict().items()}
            decoder_state = {k: v.detach().cpu().clone() for k, v in decoder.state_dict().items()}
    finally:
        if num_threads is not None:
            torch.set_num_threads(saved_threads)
    seconds = time.perf_counter() - started

    recon_hist = recon_hist[:steps].copy()
    kl_hist = kl_hist[:steps].copy()
    tail = min(config.window, steps)
    every, recon_blocks = _block_means(recon_hist, HISTORY_POINTS)
    _, kl_blocks = _block_means(kl_hist, HISTORY_POINTS)
    final_recon = math.fsum(float(x) for x in recon_hist[-tail:]) / tail
    final_kl = math.fsum(float(x) for x in kl_hist[-tail:]) / tail
    metadata: dict[str, Any] = {
        "schema": METADATA_SCHEMA_VERSION,
        "key": key,
        "config": config.to_dict(),
        "dataset": {
            "fingerprint": dataset_fingerprint(dataset),
            "source_key": source_key,
            "task": dataset.metadata.task,
            "transitions": n,
            "episodes": dataset.n_episodes,
        },
        "steps": steps,
        "seconds": seconds,
        "steps_per_second": steps / seconds if seconds > 0 else None,
        "stop_reason": stop_reason,
        "plateau_step": detector.stopped_at,
        "final_recon_loss": final_recon,
        "final_kl_loss": final_kl,
        "final_loss": final_recon + float(config.beta) * final_kl,
        "final_window": tail,
        "plateau_checks": [c.to_dict() for c in detector.checks],
        "loss_history": {"every": every, "recon": recon_blocks, "kl": kl_blocks},
        "versions": _versions(),
        "device": str(device),
        "num_threads": num_threads if num_threads is not None else saved_threads,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    return CVAEArtifact(
        key=key,
        architecture=arch,
        encoder_state=encoder_state,
        decoder_state=decoder_state,
        metadata=metadata,
        recon_history=recon_hist,
        kl_history=kl_hist,
    )
