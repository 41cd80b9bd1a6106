"""Batching on the study's clock: a small study end to end at ``--batch K`` and ``--batch 1``, beside the kernel.

    python benchmarks/clock.py [--spec studies/quickstart.yaml] [--trials 8] [--policy-steps 600]
                               [--eval-every 300] [--batch 4] [--threads 1] [--registry fresh|warm]
                               [--no-kernel]

In one run, on one machine, one after the other (nothing else should run beside it):

1. **end to end**: ``autorl optimize`` of the spec's study cut to ``--trials`` trials of
   ``--policy-steps`` steps (its dataset, collected once before any timing and shared; a fresh
   SQLite database and artifact store for each arm, so each trains its own CVAEs), at
   ``--batch K`` and at ``--batch 1`` (the single-trial d3rlpy path), each a fresh process on
   ``--threads`` torch threads; the wall time of each process, its trials and their policy steps;
2. **the kernel**: ``benchmarks/batched.py --ks K`` at the same trial settings and threads (batched K
   against sequential d3rlpy, policy steps/s over training time alone), on that script's own
   scripted Reach data and default networks (256 units: the quickstart's).

With ``--registry warm`` both arms instead share one database and artifact store whose CVAEs an
untimed warm-up study (same spec, same sampler seed, ``--batch K``) trained first, so the timed arms
reuse every latent space, as a second study on the same data does: what is left is the trial
machinery batching acts on (the fixed per-trial costs beside the updates). An arm that still trains
a key (the warm-up never sampled it) shows it in its CVAE row.

It prints each arm's phases (start to the first trial, CVAE training, policy updates, evaluations,
what follows the last trial), the end-to-end ratio (batch 1 wall / batch K wall, and the same per policy step, since
pruning may stop different trials), the kernel's ratio, and the end-to-end ratio as a fraction of
the kernel's: how much of the kernel's gain a user timing the study sees.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import yaml

HERE = Path(__file__).resolve().parent


def _arm(
    spec: dict[str, Any], root: Path, batch: int, threads: int, *, shared: Path | None = None, name: str | None = None
) -> dict[str, Any]:
    """One ``autorl optimize`` process, timed: in its own database and artifact store, or in ``shared``'s."""
    import optuna

    name = name or f"clock-b{batch}"
    d = root / name
    d.mkdir()
    home = shared if shared is not None else d
    data = {
        **spec,
        "name": name,
        "storage": {
            **spec.get("storage", {}),
            "url": f"sqlite:///{home / 'study.db'}",
            "artifacts": str(home / "artifacts"),
        },
    }
    path = d / "spec.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    cmd = [sys.executable, "-m", "autorl.cli", "optimize", str(path), "--batch", str(batch), "--threads", str(threads)]
    cmd += ["--precision", "fp32", "--json"]
    launched = datetime.now()  # Optuna's trial timestamps are naive local times
    t = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    if res.returncode != 0:
        raise SystemExit(f"batch {batch}: autorl optimize failed ({res.returncode}):\n{res.stderr[-2000:]}")
    study = optuna.load_study(study_name=data["name"], storage=data["storage"]["url"])
    trials = study.get_trials(deepcopy=False)
    steps = sum(int(max(t.intermediate_values, default=0)) for t in trials)
    states = [t.state.name for t in trials]
    summary = json.loads(res.stdout[res.stdout.index("{") :])
    return {
        "batch": batch,
        "wall_seconds": wall,
        "complete": states.count("COMPLETE"),
        "pruned": states.count("PRUNED"),
        "policy_steps": steps,
        "best_value": study.best_value if states.count("COMPLETE") else None,
        "phases": _phases(trials, launched, wall, float(summary["compute"]["cvae_seconds_trained"])),
    }


def _phases(trials: list[Any], launched: datetime, wall: float, cvae_seconds: float) -> dict[str, float]:
    """Where the arm's wall seconds went, from its trials' timestamps and recorded seconds.

    ``policy_seconds`` and ``eval_seconds`` are each trial's share of its batch's training and
    evaluation time (their sum is the training loop's wall time); the CVAE seconds are summed over
    the keys trained (side by side, their wall time is less than their sum).
    """
    starts = [t.datetime_start for t in trials if t.datetime_start is not None]
    ends = [t.datetime_complete for t in trials if t.datetime_complete is not None]
    policy = sum(float(t.user_attrs.get("policy_seconds", 0.0)) for t in trials)
    evals = sum(float(t.user_attrs.get("eval_seconds", 0.0)) for t in trials)
    return {
        "start_to_first_trial": (min(starts) - launched).total_seconds(),
        "first_trial_to_last_end": (max(ends) - min(starts)).total_seconds(),
        "cvae_training_summed": cvae_seconds,
        "policy_updates": policy,
        "evaluations": evals,
        "after_last_trial": wall - (max(ends) - launched).total_seconds(),
    }


_PHASE_ROWS = (
    ("start_to_first_trial", "process start, imports, storage and dataset checks, until the first trial"),
    ("first_trial_to_last_end", "first trial asked → last trial finished"),
    ("cvae_training_summed", "of which CVAE training (summed over keys; side by side it overlaps)"),
    ("policy_updates", "of which policy updates (trials' shares of their batches)"),
    ("evaluations", "of which evaluations during training"),
    ("after_last_trial", "after the last trial: held-out tests, keeping policies, summary, exit"),
)


def _print_phases(arms: list[dict[str, Any]]) -> None:
    head = " | ".join(f"--batch {a['batch']}" for a in arms)
    print(f"| phase (seconds) | {head} |")
    print("|---|" + "---:|" * len(arms))
    for key, label in _PHASE_ROWS:
        print(f"| {label} | " + " | ".join(f"{a['phases'][key]:.1f}" for a in arms) + " |")
    print("| wall | " + " | ".join(f"{a['wall_seconds']:.1f}" for a in arms) + " |")


def _kernel(args: argparse.Namespace, spec: dict[str, Any], root: Path) -> dict[str, Any]:
    b = spec["budget"]
    out = root / "kernel.json"
    cmd = [
        sys.executable,
        str(HERE / "batched.py"),
        "--ks",
        str(args.batch),
        "--precision",
        "fp32",
        "--steps",
        str(args.policy_steps),
        "--eval-every",
        str(args.eval_every),
        "--seeds",
        str(b.get("eval_seeds", 5)),
        "--episodes",
        str(b.get("eval_episodes", 2)),
        "--threads",
        str(args.threads),
        "--json",
        str(out),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"benchmarks/batched.py failed:\n{res.stderr[-2000:]}")
    print(res.stdout.strip())
    doc = json.loads(out.read_text())
    rows = {r["path"]: r for r in doc["speed"]}
    seq, bat = rows["sequential d3rlpy"], rows["batched fp32"]
    return {
        "steps_ratio": bat["steps_per_s"] / seq["steps_per_s"],
        "trials_per_hour_ratio": bat["trials_per_hour"] / seq["trials_per_hour"],
        "batched_fraction_of_peak": bat["fraction_of_peak"],
        "sequential_fraction_of_peak": seq["fraction_of_peak"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", type=Path, default=Path("studies/quickstart.yaml"))
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--policy-steps", type=int, default=600)
    ap.add_argument("--eval-every", type=int, default=300)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--registry",
        choices=("fresh", "warm"),
        default="fresh",
        help="fresh: each arm trains its own CVAEs; warm: both reuse the CVAEs of an untimed warm-up study",
    )
    ap.add_argument("--no-kernel", action="store_true", help="skip benchmarks/batched.py")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    from batched import cpu_flags

    from autorl.study import load_spec, prepare_dataset

    spec = load_spec(args.spec)
    prepare_dataset(spec)  # collected once, before any timing
    data = spec.model_dump(mode="json", exclude_none=True)
    data["dataset"]["path"] = str(spec.dataset_path.resolve())
    data["budget"].update({"n_trials": args.trials, "policy_steps": args.policy_steps, "eval_every": args.eval_every})
    ev = data.setdefault("evaluation", {})
    ev["test_top_k"] = min(int(ev.get("test_top_k", 5)), args.trials)  # a spec rule: at most n_trials
    print(f"{cpu_flags()}; {os.cpu_count()} CPUs, usable {len(os.sched_getaffinity(0))}; fp32; "
          f"{args.threads} torch thread(s); load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    print(
        f"{args.spec}: {args.trials} trials × {args.policy_steps} policy steps, evaluation every {args.eval_every}; "
        f"registry {args.registry}"
    )
    with tempfile.TemporaryDirectory(prefix="autorl-clock-") as tmp:
        root = Path(tmp)
        shared = None
        if args.registry == "warm":
            shared = root / "shared"
            shared.mkdir()
            warm = _arm(data, root, args.batch, args.threads, shared=shared, name="clock-warm-up")
            print(
                f"warm-up (untimed): {warm['wall_seconds']:.1f} s, "
                f"{warm['phases']['cvae_training_summed']:.1f} s of CVAE training into the shared registry"
            )
        arms = [_arm(data, root, k, args.threads, shared=shared) for k in (args.batch, 1)]
        kernel = None if args.no_kernel else _kernel(args, data, root)
    batched, single = arms
    for a in arms:
        print(
            f"--batch {a['batch']:<3} wall {a['wall_seconds']:7.1f} s  trials complete/pruned {a['complete']}/{a['pruned']}"
            f"  policy steps {a['policy_steps']}  best {a['best_value']}"
        )
    _print_phases(arms)
    wall_ratio = single["wall_seconds"] / batched["wall_seconds"]
    per_step = (single["wall_seconds"] / single["policy_steps"]) / (batched["wall_seconds"] / batched["policy_steps"])
    print(f"end to end: {wall_ratio:.2f}× faster at --batch {args.batch} ({per_step:.2f}× per policy step)")
    doc: dict[str, Any] = {
        "arms": arms,
        "registry": args.registry,
        "wall_ratio": wall_ratio,
        "per_step_ratio": per_step,
        "cpu": cpu_flags(),
    }
    if kernel is not None:
        doc["kernel"] = kernel
        print(
            f"kernel (benchmarks/batched.py, K = {args.batch} vs sequential d3rlpy): {kernel['steps_ratio']:.2f}× policy "
            f"steps/s, {kernel['trials_per_hour_ratio']:.2f}× trials/h; end to end is "
            f"{wall_ratio / kernel['steps_ratio']:.2f} of the kernel's ratio ({per_step / kernel['steps_ratio']:.2f} per step)"
        )
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
