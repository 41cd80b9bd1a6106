"""Batched trials against K sequential decoupled d3rlpy runs, side by side in one run.

    python benchmarks/batched.py [--ks 1,2,4,8,16] [--steps 300] [--eval-every 150] [--seeds 2 --episodes 5]
                                 [--precision fp32,bf16] [--device cpu] [--quality --quality-steps 6000]

For each K, one fresh worker process (one torch thread, so its peak RSS is its own) runs

* **sequential**: K decoupled d3rlpy PLAS runs one after the other (:func:`autorl.run.run`, the
  single-trial path a study takes today), each ``--steps`` policy steps with an evaluation every
  ``--eval-every`` steps (``--seeds`` × ``--episodes`` episodes, one reused vector env);
* **batched**: the same K runs (same hyperparameters, seeds and evaluation protocol) in one
  :class:`~autorl.run.BatchedRunner` (K members on :class:`~autorl.policy.BatchedPLAS`, one
  batched evaluation), for each ``--precision``.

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


def _worker(job: dict[str, Any], queue: Any) -> None:
    import torch

    torch.set_num_threads(1)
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
            records = []
            while runner.live:
                records += [r for _, r in runner.advance()]
            ev.close()
            train_s = sum(r.policy_seconds for r in records)
    wall = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    queue.put({"train_seconds": train_s, "wall_seconds": wall, "peak_rss_mb": rss_mb})


def _measure(job: dict[str, Any]) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    p = ctx.Process(target=_worker, args=(job, queue))
    p.start()
    out: dict[str, Any] = queue.get()
    p.join()
    return out


def bench_speed(args: argparse.Namespace, data: Path, url: str, artifacts: str) -> list[dict[str, Any]]:
    protocol = {
        "steps": args.steps,
        "eval_every": args.eval_every,
        "seeds": args.seeds,
        "episodes": args.episodes,
        "cvae_steps": args.cvae_steps,
    }
    rows = []
    print(
        f"\n{'K':>3} {'path':<16} {'policy steps/s':>15} {'× seq':>7} {'trials/h':>9} {'× seq':>7} "
        f"{'train s':>8} {'wall s':>7} {'peak RSS MB':>12}"
    )
    for k in args.ks:
        base = {
            "data": str(data),
            "url": url,
            "artifacts": artifacts,
            "k": k,
            "protocol": protocol,
            "device": args.device,
        }
        seq = _measure({**base, "mode": "sequential", "precision": "fp32"})
        results = [("sequential d3rlpy", seq)]
        for prec in args.precision:
            results.append((f"batched {prec}", _measure({**base, "mode": "batched", "precision": prec})))
        seq_rate = k * args.steps / seq["train_seconds"]
        seq_tph = k / seq["wall_seconds"] * 3600
        for name, r in results:
            rate = k * args.steps / r["train_seconds"]
            tph = k / r["wall_seconds"] * 3600
            rows.append({"k": k, "path": name, "steps_per_s": rate, "trials_per_hour": tph, **r})
            print(
                f"{k:>3} {name:<16} {rate:>15.1f} {rate / seq_rate:>7.2f} {tph:>9.1f} {tph / seq_tph:>7.2f} "
                f"{r['train_seconds']:>8.1f} {r['wall_seconds']:>7.1f} {r['peak_rss_mb']:>12.0f}"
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
            print(
                f"torch {torch.__version__}, device {args.device}, one thread per process; {args.steps} policy steps "
                f"per trial, evaluation every {args.eval_every} ({args.seeds} × {args.episodes} episodes)"
            )
            doc["speed"] = bench_speed(args, data, url, artifacts)
        if args.quality:
            doc["quality"] = bench_quality(args, root)
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
