"""Rollout throughput vs the raw ``env.step`` rate, measured side by side in one run.

    python benchmarks/collect.py [--task FetchReachDense] [--episodes 400] [--workers 2]

Raw rate: random actions through ``env.step`` with resets, one process per worker (no
policy, no recording). Rollout rate: ``collect_dataset`` with the scripted behaviours
(policy call, flattening, success checks, array assembly), same number of processes.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np

from autorl.data import collect_dataset, make_env, resolve_task, scripted_behaviours


def _raw_steps(args: tuple[str, int]) -> float:
    task, n = args
    env = make_env(task)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(n, 4)).astype(np.float32)
    t0 = time.perf_counter()
    for i in range(n):
        _, _, term, trunc, _ = env.step(actions[i])
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="FetchReachDense")
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--raw-steps", type=int, default=5000)
    a = p.parse_args()
    task = resolve_task(a.task)
    print(f"task={task.name} cpus={os.cpu_count()} workers={a.workers}")
    for workers in sorted({1, a.workers}):
        with mp.get_context("forkserver").Pool(workers) as pool:
            pool.map(_raw_steps, [(task.name, 200)] * workers)  # warm the workers (imports, env build)
            t0 = time.perf_counter()
            rates = pool.map(_raw_steps, [(task.name, a.raw_steps)] * workers)
            wall = time.perf_counter() - t0
        raw = a.raw_steps * workers / wall
        t0 = time.perf_counter()
        ds = collect_dataset(
            task=task.name,
            behaviours=scripted_behaviours(task.name),
            n_episodes=a.episodes,
            seed=0,
            behaviour_policy="scripted",
            workers=workers,
            progress=False,
        )
        seconds = time.perf_counter() - t0
        rollout = ds.n_transitions / seconds
        print(
            f"workers={workers}: raw env.step {raw:8.0f} steps/s (per process {np.mean(rates):.0f}) | "
            f"rollout {rollout:8.0f} transitions/s ({ds.n_transitions} transitions, {ds.n_episodes} episodes, "
            f"{seconds:.2f}s incl. process start) | ratio rollout/raw = {rollout / raw:.2f}"
        )


if __name__ == "__main__":
    main()
