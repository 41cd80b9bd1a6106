"""Helpers shared by the reproduction tests (imported as ``tests.reproduce.reproduce_helpers``).

Fake run results (no training), a minimal spec body, and the shipped reproduction specs.
tests/report/ uses them too, for the tables and figures of a fake reproduction.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from autorl.reproduce import (
    CONFIGURATION_NAMES,
    ReproduceResult,
    RunResult,
    load_reproduce_spec,
    plan_reproduction,
    summarize_runs,
)

STUDIES = Path(__file__).resolve().parents[2] / "studies"
TASK_SPECS = {
    "FetchReachDense": "reproduce-reach.yaml",
    "FetchPushDense": "reproduce-push.yaml",
    "FetchPickAndPlaceDense": "reproduce-pickandplace.yaml",
    "FetchSlideDense": "reproduce-slide.yaml",
}


def spec_body(**overrides: Any) -> dict[str, Any]:
    """A reproduction spec's data: one ``smoke`` scale, ``overrides`` on top of the body."""
    body: dict[str, Any] = {
        "name": "t",
        "task": "FetchReachDense",
        "scales": {"smoke": {"total_steps": 600, "window_scale": 0.004, "dataset": {"collect": {"episodes": 20}}}},
    }
    body.update(overrides)
    return {"reproduce": body}


def fake_run(
    name: str,
    s: int,
    per_seed: tuple[float, ...],
    *,
    steps: int = 100,
    seconds: float = 1.0,
    recon: float | None = 0.1,
    reused: bool = False,
    key: str = "k",
) -> RunResult:
    """One run file's content, made up (no training); ``per_seed`` are the evaluation seeds' means."""
    kind_coupled = name == "baseline"
    return RunResult(
        name=name,
        seed_index=s,
        seed=s,
        run_key=key,
        eval_seeds=tuple(range(len(per_seed))),
        per_seed=per_seed,
        episode_rewards=tuple((v, v) for v in per_seed),
        success_rate=0.5,
        cvae_key=None if kind_coupled else f"cvae-{name}-{s}",
        cvae_reused=reused,
        cvae_steps=steps,
        cvae_seconds=seconds,
        cvae_stop_reason="coupled" if kind_coupled else "plateau",
        final_recon_loss=None if kind_coupled else recon,
        plateau_checks=(
            {"step": 40, "mu_prev": 1.0, "mu_curr": 0.5, "delta": 0.5, "counter": 0},
            {"step": 60, "mu_prev": 0.5, "mu_curr": 0.49, "delta": 0.02, "counter": 1},
        ),
        loss_curve={"every": 10, "recon": [1.0, 0.5, 0.3]},
        policy_steps=300,
        policy_seconds=3.0 + s,
        eval_seconds=0.5,
        wall_seconds=seconds + 3.5 + s,
    )


def fake_runs(n_seeds: int) -> list[RunResult]:
    """Every configuration × ``n_seeds`` training seeds, with noisy rewards around fixed offsets."""
    rng = np.random.default_rng(1)
    steps = {"baseline": 300, "fixed": 300, "adaptive-3-5k": 240, "adaptive-6-10k": 120, "adaptive-10-15k": 60}
    offset = {"baseline": -10.0, "fixed": -10.5, "adaptive-3-5k": -9.5, "adaptive-6-10k": -8.0, "adaptive-10-15k": -9.0}
    return [
        fake_run(
            n, s, tuple(float(x) for x in offset[n] + rng.normal(0, 0.3, 10)), steps=steps[n], seconds=steps[n] / 100
        )
        for s in range(n_seeds)
        for n in CONFIGURATION_NAMES
    ]


def fake_result(tmp_path: Path, n_seeds: int = 1) -> ReproduceResult:
    """A finished smoke reproduction of FetchReachDense made of :func:`fake_runs` (nothing trained)."""
    spec = load_reproduce_spec(STUDIES / "reproduce-reach.yaml")
    plan = plan_reproduction(spec, "smoke")
    runs = fake_runs(n_seeds)
    return ReproduceResult(
        plan=plan,
        train_seeds=n_seeds,
        configurations=summarize_runs(runs, order=CONFIGURATION_NAMES, rng=np.random.default_rng(0)),
        runs=tuple(runs),
        out_dir=tmp_path / "FetchReachDense-smoke",
        dataset={
            "path": "x.h5",
            "fingerprint": "f",
            "episodes": 20,
            "transitions": 400,
            "behaviour_policy": "scripted",
        },
        distilled={"key": "d", "episodes": 10, "transitions": 200, "alpha": 0.5, "k": 40},
        stage_seconds={
            "dataset_seconds": 2.0,
            "dataset_collected": True,
            "distill_seconds": 0.5,
            "distill_cached": False,
        },
        command="autorl reproduce studies/reproduce-reach.yaml --scale smoke",
    )
