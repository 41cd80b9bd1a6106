"""CVAE pre-training: our steps/s against d3rlpy PLAS's own warm-up, and adaptive steps to convergence.

    python benchmarks/cvae.py [--data reach.h5 | --episodes 1000] [--alpha 0.5] [--k 200]
                              [--throughput-steps 2000] [--max-steps 60000] [--verify] [--out result.json]

Data: a FetchReach dataset from ``autorl collect --task FetchReachDense --behaviour scripted``
(scripted controllers, *not* the paper's DDPG+HER data), then, as in the paper's Stage 1, the
CVAE is trained on the distilled top-α subset D′ (Algorithm 1; ``--alpha 0`` trains on all of
it). ``--data`` reuses an existing dataset file.

1. **Throughput** on the same D′ in the same process, alternating twice (best of two each):
   ``fit_cvae`` (d3rlpy's own VAE modules, our loop with the plateau detector and loss history)
   against d3rlpy's ``PLAS.fit`` during its warm-up (``warmup_steps`` larger than the run, so
   every update is ``update_imitator`` only), same batch size (100), same networks (256, 256),
   one torch thread each. Reported: steps/s, CPU steps/s (``process_time``; steadier on a shared
   machine) and the ratio ours / d3rlpy.
2. **Steps to convergence** for (δ, W) = (3 %, 5k), (6 %, 10k), (10 %, 15k) with P = 2. Training
   does not depend on (δ, W, P), only *when* it stops does (the run is bit-deterministic for a
   seed on CPU), so ONE run of ``--max-steps`` updates records the per-step reconstruction loss
   and the plateau rule is replayed on it for each setting: the replayed stopping step is
   exactly where an adaptive run with that setting stops (``--verify`` retrains the earliest
   one adaptively and checks). A setting that has not converged by the cap is reported as
   "> cap". The speed-up is against a fixed 500k-step warm-up (d3rlpy PLAS's default, the
   paper's baseline): in steps (500k / stop step) and in estimated seconds (500k at d3rlpy's
   warm-up rate against the stop step at ours). The paper (Appendix B) reports 2.5×–8.9×.

The cap matters: W = 15k checks need |L| ≥ 30k, and P = 2 stops at 45k at the earliest, so the
default cap is 60k updates (about 5 minutes at ~200 steps/s on one core).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

SETTINGS = [(0.03, 5_000), (0.06, 10_000), (0.10, 15_000)]
PATIENCE = 2
FIXED_WARMUP = 500_000


def _load_data(args: argparse.Namespace, tmp: Path) -> tuple[Any, str]:
    from autorl.data import load_dataset, make_synthetic_dataset

    if args.data:
        return load_dataset(args.data), f"{args.data}"
    path = tmp / "reach.h5"
    cmd = [
        str(Path(sys.executable).with_name("autorl")),
        "collect",
        "--task",
        "FetchReachDense",
        "--behaviour",
        "scripted",
        "--episodes",
        str(args.episodes),
        "--seed",
        str(args.seed),
        "--workers",
        str(args.workers),
        "--out",
        str(path),
        "--json",
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        print(f"autorl collect failed ({proc.stderr.strip()[-300:]}); using synthetic FetchReach-shaped data")
        ds = make_synthetic_dataset(task="FetchReachDense", n_episodes=args.episodes, max_length=50, seed=args.seed)
        return ds, f"synthetic FetchReach-shaped, {args.episodes} episodes"
    print(f"collected {args.episodes} scripted FetchReachDense episodes in {time.perf_counter() - t0:.0f}s")
    return load_dataset(path), f"autorl collect --task FetchReachDense --behaviour scripted --episodes {args.episodes}"


def _distill(ds: Any, alpha: float, k: int, seed: int) -> Any:
    if alpha <= 0:
        return ds
    from autorl.distill import DistillConfig, distill_dataset

    t0 = time.perf_counter()
    result = distill_dataset(ds, DistillConfig(alpha=alpha, k=k, seed=seed), progress=False)
    print(
        f"distilled D′: top α={alpha} → {result.n_selected} episodes, {result.dataset.n_transitions} transitions "
        f"(k={k}) in {time.perf_counter() - t0:.0f}s"
    )
    return result.dataset


def _ours(ds: Any, steps: int, seed: int) -> dict[str, float]:
    from autorl.latent import CVAEConfig, fit_cvae

    c0 = time.process_time()
    art = fit_cvae(ds, CVAEConfig(fixed_steps=steps, seed=seed), progress=False, num_threads=1)
    cpu = time.process_time() - c0
    return {"steps_per_s": steps / art.seconds, "cpu_steps_per_s": steps / cpu}


def _d3rlpy_warmup(ds: Any, steps: int, seed: int) -> dict[str, float]:
    import d3rlpy
    import torch
    from d3rlpy.logging import NoopAdapterFactory

    torch.set_num_threads(1)
    d3rlpy.seed(seed)
    with contextlib.redirect_stdout(io.StringIO()):  # d3rlpy's structlog chatter
        plas = d3rlpy.algos.PLASConfig(batch_size=100, warmup_steps=10 * steps).create(device="cpu")
        mdp = ds.to_d3rlpy()
        plas.build_with_dataset(mdp)
        t0, c0 = time.perf_counter(), time.process_time()
        plas.fit(
            mdp,
            n_steps=steps,
            n_steps_per_epoch=steps,
            logger_adapter=NoopAdapterFactory(),
            show_progress=False,
            save_interval=10**9,
        )
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"steps_per_s": steps / seconds, "cpu_steps_per_s": steps / cpu}


def _throughput(ds: Any, steps: int, seed: int) -> dict[str, Any]:
    runs: dict[str, list[dict[str, float]]] = {"ours": [], "d3rlpy": []}
    _ours(ds, 50, seed)  # warm both paths up (imports, allocator)
    _d3rlpy_warmup(ds, 50, seed)
    for _ in range(2):
        runs["d3rlpy"].append(_d3rlpy_warmup(ds, steps, seed))
        runs["ours"].append(_ours(ds, steps, seed))
    best = {name: {k: max(r[k] for r in rs) for k in rs[0]} for name, rs in runs.items()}
    return {
        "steps": steps,
        "ours": best["ours"],
        "d3rlpy_plas_warmup": best["d3rlpy"],
        "ratio": best["ours"]["steps_per_s"] / best["d3rlpy"]["steps_per_s"],
        "cpu_ratio": best["ours"]["cpu_steps_per_s"] / best["d3rlpy"]["cpu_steps_per_s"],
        "runs": runs,
    }


def _convergence(ds: Any, max_steps: int, seed: int, tput: dict[str, Any]) -> dict[str, Any]:
    from autorl.latent import CVAEConfig, fit_cvae, replay_plateau

    print(f"training {max_steps} updates once to record the per-step loss …")
    art = fit_cvae(ds, CVAEConfig(fixed_steps=max_steps, window=5_000, seed=seed), progress=True, num_threads=1)
    assert art.recon_history is not None
    rate = art.steps / art.seconds
    d3_rate = tput["d3rlpy_plas_warmup"]["steps_per_s"]
    fixed_seconds = FIXED_WARMUP / d3_rate
    rows = []
    for delta, window in SETTINGS:
        det = replay_plateau(art.recon_history, delta=delta, window=window, patience=PATIENCE)
        stop = det.stopped_at
        rows.append(
            {
                "delta": delta,
                "window": window,
                "patience": PATIENCE,
                "stop_step": stop,
                "converged": stop is not None,
                "checks": [(c.step, round(c.delta, 4), c.counter) for c in det.checks],
                "final_recon_loss": float(art.recon_history[(stop or max_steps) - window : stop or max_steps].mean()),
                "speedup_steps_vs_500k": FIXED_WARMUP / stop if stop else None,
                "est_seconds": stop / rate if stop else None,
                "speedup_seconds_vs_500k": fixed_seconds / (stop / rate) if stop else None,
            }
        )
    base = rows[0]["stop_step"]
    for r in rows:
        r["speedup_vs_3pct_5k"] = base / r["stop_step"] if base and r["stop_step"] else None
    return {
        "max_steps": max_steps,
        "train_seconds": art.seconds,
        "steps_per_s": rate,
        "fixed_500k_est_seconds_d3rlpy": fixed_seconds,
        "recon_at": {s: float(art.recon_history[s - 1]) for s in (1, 1000, 5000, max_steps) if s <= max_steps},
        "settings": rows,
    }


def _verify(ds: Any, conv: dict[str, Any], seed: int) -> dict[str, Any] | None:
    from autorl.latent import CVAEConfig, fit_cvae

    done = [r for r in conv["settings"] if r["stop_step"]]
    if not done:
        return None
    r = min(done, key=lambda r: r["stop_step"])
    cfg = CVAEConfig(delta=r["delta"], window=r["window"], patience=PATIENCE, max_steps=conv["max_steps"], seed=seed)
    art = fit_cvae(ds, cfg, progress=False, num_threads=1)
    return {"delta": r["delta"], "window": r["window"], "replayed": r["stop_step"], "adaptive_run": art.steps}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="an existing dataset .h5 (default: collect one)")
    p.add_argument("--episodes", type=int, default=1000, help="episodes to collect (default 1000)")
    p.add_argument("--workers", type=int, default=2, help="rollout processes for collection")
    p.add_argument("--alpha", type=float, default=0.5, help="distillation ratio for D′ (0: no distillation)")
    p.add_argument("--k", type=int, default=200, help="clusters for distillation (paper: 2000 at 1.3M transitions)")
    p.add_argument("--throughput-steps", type=int, default=2_000, help="updates per throughput run")
    p.add_argument("--max-steps", type=int, default=60_000, help="cap of the convergence run (≥ 45k for W=15k, P=2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--verify", action="store_true", help="retrain the earliest-stopping setting adaptively")
    p.add_argument("--out", help="write the full result as JSON here")
    args = p.parse_args()

    import torch

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        ds, source = _load_data(args, Path(tmp))
    d_prime = _distill(ds, args.alpha, args.k, args.seed)
    print(f"data: {source}; D: {ds.n_transitions} transitions; D′: {d_prime.n_transitions} transitions")

    tput = _throughput(d_prime, args.throughput_steps, args.seed)
    o, d = tput["ours"], tput["d3rlpy_plas_warmup"]
    print(
        f"\nthroughput ({args.throughput_steps} updates, batch 100, 256×256, 1 thread): "
        f"ours {o['steps_per_s']:.0f} steps/s ({o['cpu_steps_per_s']:.0f} per CPU-s), "
        f"d3rlpy PLAS warm-up {d['steps_per_s']:.0f} steps/s ({d['cpu_steps_per_s']:.0f} per CPU-s); "
        f"ratio {tput['ratio']:.2f}× (CPU {tput['cpu_ratio']:.2f}×)"
    )

    conv = _convergence(d_prime, args.max_steps, args.seed, tput)
    print(f"\nsteps to convergence (P={PATIENCE}; cap {args.max_steps}; one run of {conv['train_seconds']:.0f}s):")
    print(f"{'δ':>5} {'W':>6} {'stop step':>10} {'vs 500k':>8} {'est s':>7} {'vs 500k (s)':>11} {'vs (3%,5k)':>10}")
    for r in conv["settings"]:
        stop = r["stop_step"]
        fmt = lambda v, f: f.format(v) if v is not None else "-"  # noqa: E731
        print(
            f"{r['delta']:>5.0%} {r['window']:>6} {stop if stop else '> ' + str(args.max_steps):>10} "
            f"{fmt(r['speedup_steps_vs_500k'], '{:.1f}×'):>8} {fmt(r['est_seconds'], '{:.0f}'):>7} "
            f"{fmt(r['speedup_seconds_vs_500k'], '{:.1f}×'):>11} {fmt(r['speedup_vs_3pct_5k'], '{:.2f}×'):>10}"
        )
    print(
        f"fixed 500k warm-up at d3rlpy's rate: ≈{conv['fixed_500k_est_seconds_d3rlpy']:.0f}s "
        f"({FIXED_WARMUP} / {d['steps_per_s']:.0f} steps/s); paper (Appendix B): 2.5×–8.9×"
    )
    result: dict[str, Any] = {"data": source, "throughput": tput, "convergence": conv}
    if args.verify:
        v = _verify(d_prime, conv, args.seed)
        result["verify"] = v
        print(f"verify: {v}")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
