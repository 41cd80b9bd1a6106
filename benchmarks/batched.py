"""Batched trials against K sequential decoupled d3rlpy runs, side by side in one run.

    python benchmarks/batched.py [--ks 1,2,4,8,16] [--steps 300] [--eval-every 150] [--seeds 2 --episodes 5]
                                 [--precision fp32,bf16] [--device cpu] [--threads 1]
                                 [--quality --quality-steps 6000]

For each K, one fresh worker process (``--threads`` torch threads, default 1; its own process so
that its peak RSS is its own) runs

* **sequential**: K decoupled d3rlpy PLAS runs one after the other (:func:`autorl.run.run`, the
  single-trial path a study takes today), each ``--steps`` policy steps with an evaluation every
  ``--eval-every`` steps (``--seeds`` × ``--episodes`` episodes, one reused vector env);
* **batched**: the same K runs (same hyperparameters, seeds and evaluation protocol) in one
  :class:`~autorl.run.BatchedRunner` (K members on :class:`~autorl.policy.BatchedPLAS`, one
  batched evaluation), for each ``--precision``.

**Against the hardware.** The same run measures the CPU's (or GPU's) matmul peak: the best of
8 fp32 ``2048² × 2048²`` products on the same threads (and bf16 where the hardware runs it
natively), and prints each path's GFLOP/s, the analytic matmul FLOPs of one member's update
(:meth:`~autorl.policy.BatchedPLAS.update_flops`, equal to what ``torch.utils.flop_counter``
counts: tested) times its policy steps/s, and that as a fraction of the peak. The fraction, not the
ratio to d3rlpy, says how far from the limit a path is; the CPU model and flags are printed too.

It prints aggregate policy steps/s over the training time alone (K × steps / seconds in
updates), trials/hour over the whole wall time (training + evaluation + set-up), the ratio to
sequential, and each process's peak RSS. All K members share one CVAE (fitted once before the
timings; the registry's part is the same for both paths and not timed here). The machine's other
load hits both paths alike because they alternate per K.

``--quality``: does bf16 learn the same as fp32? Three training seeds of the default
``PolicyConfig`` on a scripted FetchReachDense dataset, ``--quality-steps`` policy steps each,
trained as one batch of 3 in fp32 and in bf16, then the 10 × 10 evaluation (mean ± std over the
seeds) — the figure that decides the default precision.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _setup(root: Path, episodes: int, cvae_steps: int) -> tuple[Path, str, str]:
    """A scripted Reach dataset and one registry CVAE (built once, shared by every process)."""
    from autorl.data import collect_to_file
    from autorl.latent import CVAEConfig, CVAERegistry

    data = root / "reach.h5"
    ds = collect_to_file(
        data, task="FetchReachDense", behaviour="scripted", n_episodes=episodes, seed=0, progress=False
    )
    url, artifacts = f"sqlite:///{root / 'bench.db'}", str(root / "artifacts")
    with CVAERegistry(url, artifacts) as reg:
        reg.get_or_train(CVAEConfig(fixed_steps=cvae_steps), ds, progress=False)
    return data, url, artifacts


def _specs(data: Path, k: int, *, steps: int, eval_every: int, seeds: int, episodes: int, cvae_steps: int) -> list[Any]:
    import numpy as np

    from autorl.latent import CVAEConfig
    from autorl.policy import EvaluationConfig, PolicyConfig
    from autorl.run import DatasetRef, RunSpec

    rng = np.random.default_rng(123)
    out = []
    for i in range(k):
        policy = PolicyConfig(
            actor_learning_rate=float(10 ** rng.uniform(-5, -3)),
            critic_learning_rate=float(10 ** rng.uniform(-4, -2.5)),
            lam=float(rng.uniform(0.5, 1.0)),
        )
        out.append(
            RunSpec(
                dataset=DatasetRef(path=str(data), task="FetchReachDense"),
                distill=None,
                cvae=CVAEConfig(fixed_steps=cvae_steps),
                policy=policy,
                evaluation=EvaluationConfig(n_seeds=seeds, n_episodes=episodes, vectorization="sync"),
                steps=steps,
                eval_every=eval_every,
                seed=i,
            )
        )
    return out


def matmul_peak(dtype: str, *, threads: int, device: str = "cpu", n: int = 2048, repeats: int = 8) -> float:
    """The best GFLOP/s of an ``n × n`` by ``n × n`` matmul in ``dtype`` on ``threads`` torch threads."""
    import torch

    torch.set_num_threads(threads)
    dt = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    a = torch.randn(n, n, device=device).to(dt)
    b = torch.randn(n, n, device=device).to(dt)
    best = float("inf")
    for _ in range(repeats + 1):  # the first warms up
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        a @ b
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def cpu_flags() -> str:
    """The CPU's model and the vector/matrix flags that decide fp32 and bf16 speed."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:  # pragma: no cover - not Linux
        return "unknown CPU"
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "?")
    flags = set(next((ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("flags")), []))
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    return f"{model}; flags: {' '.join(f for f in wanted if f in flags) or 'none of ' + ', '.join(wanted)}"


def _worker(job: dict[str, Any], queue: Any) -> None:
    import torch

    torch.set_num_threads(job["threads"])
    from autorl.latent import CVAERegistry
    from autorl.policy import PolicyEvaluator
    from autorl.run import BatchedRunner, DatasetCache, prepare_cvae, run

    specs = _specs(Path(job["data"]), job["k"], **job["protocol"])
    cache = DatasetCache()
    ref = specs[0].dataset
    dataset = cache.get(ref)
    t0 = time.perf_counter()
    train_s = 0.0
    with CVAERegistry(job["url"], job["artifacts"]) as registry:
        if job["mode"] == "sequential":
            with PolicyEvaluator("FetchReachDense", specs[0].evaluation) as ev:
                for spec in specs:
                    rec = run(spec, registry=registry, evaluator=ev, datasets=cache)
                    train_s += rec.policy_seconds
        else:
            ev = PolicyEvaluator("FetchReachDense", specs[0].evaluation, members=len(specs))
            runner = BatchedRunner(
                dataset,
                fingerprint=cache.fingerprint(ref),
                slots=len(specs),
                evaluator=ev,
                device=job["device"],
                precision=job["precision"],
            )
            for spec in specs:
                cvae, _ = prepare_cvae(spec, dataset=dataset, registry=registry)
                runner.add(spec, cvae)
            flops = runner._plas.update_flops() if runner._plas is not None else None
            records = []
            while runner.live:
                records += [r for _, r in runner.advance()]
            ev.close()
            train_s = sum(r.policy_seconds for r in records)
    wall = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"train_seconds": train_s, "wall_seconds": wall, "peak_rss_mb": rss_mb}
    if job["mode"] != "sequential":
        out["update_flops"] = flops
    queue.put(out)


def _measure(job: dict[str, Any]) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    p = ctx.Process(target=_worker, args=(job, queue))
    p.start()
    out: dict[str, Any] = queue.get()
    p.join()
    return out


def bench_speed(
    args: argparse.Namespace, data: Path, url: str, artifacts: str, peaks: dict[str, float]
) -> list[dict[str, Any]]:
    protocol = {
        "steps": args.steps,
        "eval_every": args.eval_every,
        "seeds": args.seeds,
        "episodes": args.episodes,
        "cvae_steps": args.cvae_steps,
    }
    rows = []
    print(
        f"\n{'K':>3} {'path':<17} {'policy steps/s':>15} {'× seq':>7} {'GFLOP/s':>8} {'% peak':>7} "
        f"{'trials/h':>9} {'× seq':>7} {'train s':>8} {'wall s':>7} {'peak RSS MB':>12}"
    )
    for k in args.ks:
        base = {
            "data": str(data),
            "url": url,
            "artifacts": artifacts,
            "k": k,
            "protocol": protocol,
            "device": args.device,
            "threads": args.threads,
        }
        seq = _measure({**base, "mode": "sequential", "precision": "fp32"})
        results = [("sequential d3rlpy", seq)]
        for prec in args.precision:
            results.append((f"batched {prec}", _measure({**base, "mode": "batched", "precision": prec})))
        seq_rate = k * args.steps / seq["train_seconds"]
        seq_tph = k / seq["wall_seconds"] * 3600
        flops = next(r["update_flops"] for _, r in results[1:])  # the same model on every path
        for name, r in results:
            rate = k * args.steps / r["train_seconds"]
            tph = k / r["wall_seconds"] * 3600
            gflops = rate * flops / 1e9
            prec = "fp32" if name.startswith("sequential") else name.split()[-1]
            frac = gflops / peaks[prec] if prec in peaks else float("nan")
            rows.append(
                {
                    "k": k,
                    "path": name,
                    "steps_per_s": rate,
                    "trials_per_hour": tph,
                    "gflops": gflops,
                    "fraction_of_peak": frac,
                    **r,
                    "update_flops": flops,
                }
            )
            print(
                f"{k:>3} {name:<17} {rate:>15.1f} {rate / seq_rate:>7.2f} {gflops:>8.1f} {100 * frac:>6.1f}% "
                f"{tph:>9.1f} {tph / seq_tph:>7.2f} {r['train_seconds']:>8.1f} {r['wall_seconds']:>7.1f} "
                f"{r['peak_rss_mb']:>12.0f}"
            )
        sys.stdout.flush()
    return rows


def bench_quality(args: argparse.Namespace, root: Path) -> dict[str, Any]:
    """fp32 vs bf16 at equal steps on FetchReachDense (3 training seeds each, 10 × 10 evaluation)."""
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from autorl.data import collect_to_file
    from autorl.distill import DistillConfig, distill_dataset
    from autorl.latent import CVAEConfig, fit_cvae
    from autorl.policy import BatchedPLAS, EvaluationConfig, PolicyConfig, PolicyEvaluator

    ds = collect_to_file(
        root / "quality.h5", task="FetchReachDense", behaviour="scripted", n_episodes=400, seed=0, progress=False
    )
    sub = distill_dataset(ds, DistillConfig(alpha=0.5, k=200), progress=False)
    art = fit_cvae(sub.dataset, CVAEConfig(fixed_steps=args.quality_cvae_steps), progress=False)
    cfg = PolicyConfig()
    out: dict[str, Any] = {}
    ev_cfg = EvaluationConfig(n_seeds=10, n_episodes=10)
    for prec in ("fp32", "bf16"):
        b = BatchedPLAS(ds, architecture=art.architecture, group=cfg, slots=3, precision=prec)
        for s in range(3):
            b.set_member(s, artifact=art, config=cfg, seed=s)
        t0 = time.perf_counter()
        for _ in range(args.quality_steps):
            b.update()
        seconds = time.perf_counter() - t0
        rewards, success = [], []
        with PolicyEvaluator("FetchReachDense", ev_cfg) as ev:
            for s in range(3):
                r = ev.evaluate(b.export_member(s).predict)
                rewards.append(r.reward_mean)
                success.append(r.success_rate)
        out[prec] = {
            "reward_per_seed": rewards,
            "reward_mean": float(np.mean(rewards)),
            "reward_std": float(np.std(rewards)),
            "success_per_seed": success,
            "train_seconds": seconds,
        }
        print(
            f"{prec}: reward {np.mean(rewards):.3f} ± {np.std(rewards):.3f} over 3 seeds "
            f"({', '.join(f'{x:.3f}' for x in rewards)}), success {np.mean(success):.2f}, "
            f"{args.quality_steps} steps × 3 members in {seconds:.0f} s"
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ks", default="1,2,4,8,16", type=lambda s: [int(x) for x in s.split(",")])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--eval-every", type=int, default=150)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--data-episodes", type=int, default=200)
    ap.add_argument("--cvae-steps", type=int, default=200)
    ap.add_argument("--precision", default="fp32,bf16", type=lambda s: s.split(","))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of every measured process (and the peak)")
    ap.add_argument("--quality", action="store_true", help="also compare fp32 and bf16 rewards (slow)")
    ap.add_argument("--no-speed", action="store_true", help="skip the speed table (with --quality)")
    ap.add_argument("--quality-steps", type=int, default=6000)
    ap.add_argument("--quality-cvae-steps", type=int, default=5000)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    import torch

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        doc: dict[str, Any] = {}
        if not args.no_speed:
            data, url, artifacts = _setup(root, args.data_episodes, args.cvae_steps)
            from autorl.policy import resolve_precision

            peaks = {"fp32": matmul_peak("fp32", threads=args.threads, device=args.device)}
            if resolve_precision("auto", args.device) == "bf16":  # bf16 only where the hardware runs it natively
                peaks["bf16"] = matmul_peak("bf16", threads=args.threads, device=args.device)
            print(
                f"torch {torch.__version__}, device {args.device}, {args.threads} thread(s) per process; "
                f"{cpu_flags() if args.device == 'cpu' else args.device}"
            )
            print(
                "matmul peak (2048² by 2048², best of 8): "
                + ", ".join(f"{p} {g:.1f} GFLOP/s" for p, g in peaks.items())
                + f"; {args.steps} policy steps per trial, evaluation every {args.eval_every} "
                f"({args.seeds} × {args.episodes} episodes)"
            )
            doc["machine"] = {"cpu": cpu_flags(), "threads": args.threads, "matmul_peak_gflops": peaks}
            doc["speed"] = bench_speed(args, data, url, artifacts, peaks)
        if args.quality:
            doc["quality"] = bench_quality(args, root)
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
