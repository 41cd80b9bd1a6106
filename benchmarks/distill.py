"""Time and peak memory of a k = 2000 distillation at FetchReach scale and at 4× that, side by side.

    python benchmarks/distill.py [--episodes 26000] [--factor 4] [--k 2000] [--chunk-size 65536]

Data: synthetic FetchReach-shaped episodes (16-dim flat state = 10 obs + 3 achieved + 3 desired
goal, 4-dim action, at most 50 steps; half succeed after 45–50 steps, half time out at 50), so
26 000 episodes give ~1.3 M transitions. Each size is saved to HDF5 and distilled in a fresh
subprocess, which reports:

* wall and CPU seconds of ``distill_dataset`` (fingerprint, hashing, chunked k-means fit and
  assignment, TQ/SACo/success, ranking, subset copy; no cache, no progress bar); on a shared
  machine the CPU time is the steadier figure;
* peak traced allocations during the call (``tracemalloc``: numpy buffers, i.e. the memory the
  distillation adds on top of the loaded dataset);
* peak RSS of the process (``ru_maxrss``: interpreter + libraries + dataset + distillation) and
  the RSS the dataset had before the call.

Bounded memory means the traced peak grows with what must scale (per-episode arrays and the
subset D′, which is α of the input) and not with a copy of SA_global.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _child(path: str, k: int, chunk_size: int) -> None:
    import tracemalloc

    from autorl.data import load_dataset
    from autorl.distill import DistillConfig, distill_dataset

    ds = load_dataset(path, verify_fingerprint=False)
    arrays = (ds.observations, ds.actions, ds.rewards, ds.terminals, ds.timeouts, ds.final_observations)
    dataset_mb = sum(a.nbytes for a in arrays) / 2**20
    rss_before = _rss_mb()
    config = DistillConfig(alpha=0.5, k=k, chunk_size=chunk_size)
    tracemalloc.start()
    t0, c0 = time.perf_counter(), time.process_time()
    result = distill_dataset(ds, config, progress=False)
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    print(
        json.dumps(
            {
                "transitions": ds.n_transitions,
                "episodes": ds.n_episodes,
                "selected": result.n_selected,
                "seconds": seconds,
                "cpu_seconds": cpu_seconds,
                "traced_peak_mb": traced_peak / 2**20,
                "peak_rss_mb": peak_rss_mb,
                "rss_before_mb": rss_before,
                "dataset_mb": dataset_mb,
            }
        )
    )


def _make(n_episodes: int, path: Path) -> None:
    from autorl.data import make_synthetic_dataset, save_dataset

    ds = make_synthetic_dataset(
        task="FetchReachDense", n_episodes=n_episodes, max_length=50, min_length=45, success_fraction=0.5, seed=0
    )
    save_dataset(ds, path)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=26_000, help="episodes of the base size (~1.3 M transitions)")
    p.add_argument("--factor", type=int, default=4, help="the larger size is this many times the base")
    p.add_argument("--k", type=int, default=2000)
    p.add_argument("--chunk-size", type=int, default=65_536)
    p.add_argument("--child", nargs=3, metavar=("PATH", "K", "CHUNK"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        _child(a.child[0], int(a.child[1]), int(a.child[2]))
        return
    print(f"cpus={os.cpu_count()} k={a.k} chunk_size={a.chunk_size} alpha=0.5")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (a.episodes, a.episodes * a.factor):
            path = Path(tmp) / f"reach-{n}.h5"
            t0 = time.perf_counter()
            _make(n, path)
            print(f"  synthesised {n} episodes in {time.perf_counter() - t0:.1f}s", flush=True)
            out = subprocess.run(
                [sys.executable, __file__, "--child", str(path), str(a.k), str(a.chunk_size)],
                check=True,
                capture_output=True,
                text=True,
            )
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            path.unlink()
    small, large = rows
    fmt = "{:<34}{:>16}{:>16}{:>10}"
    print(fmt.format("", f"{small['transitions']:,} tr", f"{large['transitions']:,} tr", "ratio"))
    for key, label in [
        ("transitions", "transitions"),
        ("episodes", "episodes"),
        ("seconds", "distill wall time (s)"),
        ("cpu_seconds", "distill CPU time, all threads (s)"),
        ("traced_peak_mb", "traced peak during distill (MB)"),
        ("peak_rss_mb", "process peak RSS (MB)"),
        ("rss_before_mb", "RSS before distill (MB)"),
        ("dataset_mb", "dataset arrays (MB)"),
    ]:
        x, y = small[key], large[key]
        cell = (lambda v: f"{v:,.1f}") if isinstance(x, float) else (lambda v: f"{v:,}")
        print(fmt.format(label, cell(x), cell(y), f"{y / x:.2f}×"))
    rate = large["transitions"] / large["seconds"]
    print(f"throughput at the larger size: {rate:,.0f} transitions/s")


if __name__ == "__main__":
    main()
