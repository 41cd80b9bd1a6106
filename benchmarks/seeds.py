"""Seed replicates on the clock: do S training seeds per trial pick better configurations at an equal wall budget?

    python benchmarks/seeds.py [--spec studies/hopper.yaml] [--sampler-seeds 0 1 2] [--wall 600] \\
        [--batch 6] [--seeds-per-trial 3] [--eval-factor 3] [--retrain-seeds 5] [--lanes 2] \\
        [--out dashboards/results/seeds-Hopper]

Three arms, each a real ``autorl optimize`` of the spec's study per sampler seed (the sampler's
``kwargs.seed``; the study seed, so the training and tuning-evaluation seeds, stays the spec's),
each on one core and one torch thread for ``--wall`` seconds (``budget.timeout``: no trial starts
after it, trials in flight finish), at the same batch K:

* ``S1``: one training seed per trial (``seeds_per_trial: 1``), the spec's evaluation;
* ``S3``: ``--seeds-per-trial`` seeds per trial, their values' mean is what TPE and the pruner see;
* ``S1-eval3x``: one seed, ``--eval-factor`` × the evaluation episodes (the control: is it training-seed
  noise or evaluation noise that misleads the search?).

Each study's chosen configuration (its best trial by tuning value) is then retrained with
``--retrain-seeds`` fresh training seeds (``autorl retrain --batch``: the same CVAE, seeds 1000 + i as
members of one batch, each tested on the held-out seeds): the retrained mean is what the configuration is worth, the tuning value minus it
is the tuning-vs-test gap. Per arm: the mean retrained score over sampler seeds, the mean gap,
trials finished per hour, and against ``S1`` Welch's test and the difference the design can detect
(80% power, α = 0.05, the observed spreads). Writes ``results.json``, ``table.md``,
``figure.html`` and ``COMMAND.txt`` into ``--out``. Jobs run ``--lanes`` at a time, one core each;
each finished study is appended to ``--out``'s ``rows.jsonl`` at once, and a rerun skips those.

``--cost N`` measures what replicates cost instead: the same N trials (no pruning, no timeout, the
same sampler seed, so the same configurations and latent keys) at ``seeds_per_trial`` 1 and S on the
same batch K, one after the other on one core; trials/hour over the trials' span (first trial asked
to last finished) and over the process's wall, and member policy steps/s.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent


def _arms(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    return {
        "S1": {"seeds_per_trial": 1, "eval_factor": 1},
        f"S{args.seeds_per_trial}": {"seeds_per_trial": args.seeds_per_trial, "eval_factor": 1},
        f"S1-eval{args.eval_factor}x": {"seeds_per_trial": 1, "eval_factor": args.eval_factor},
    }


def _job(spec: dict[str, Any], root: Path, arm: str, cfg: dict[str, Any], seed: int, args: argparse.Namespace,
         core: int) -> dict[str, Any]:  # fmt: skip
    import optuna

    d = root / f"{arm}-seed{seed}"
    d.mkdir()
    name = f"seeds-{arm}-{seed}".replace(".", "_")
    budget = dict(spec["budget"])
    budget.update(
        {"timeout": args.wall, "n_trials": 10_000, "batch": args.batch, "seeds_per_trial": cfg["seeds_per_trial"]}
    )
    budget["eval_episodes"] = int(budget.get("eval_episodes", 2)) * cfg["eval_factor"]
    sampler = dict(spec.get("sampler") or {"name": "TPESampler"})
    sampler["kwargs"] = {**sampler.get("kwargs", {}), "seed": seed}
    data = {
        **spec,
        "name": name,
        "budget": budget,
        "sampler": sampler,
        "evaluation": {**spec.get("evaluation", {}), "test_top_k": 0},  # the retraining tests the choice
        "storage": {**spec.get("storage", {}), "url": f"sqlite:///{d / 'study.db'}", "artifacts": str(d / "artifacts")},
    }
    path = d / "spec.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    pin = ["taskset", "-c", str(core)]
    t = time.perf_counter()
    opt = [*pin, sys.executable, "-m", "autorl.cli", "optimize", str(path), "--threads", "1", "--precision", "fp32"]
    res = subprocess.run([*opt, "--json"], capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    if res.returncode != 0:
        raise SystemExit(f"{arm} seed {seed}: autorl optimize failed ({res.returncode}):\n{res.stderr[-2000:]}")
    study = optuna.load_study(study_name=name, storage=data["storage"]["url"])
    trials = study.get_trials(deepcopy=False)
    states = [t.state.name for t in trials]
    best = study.best_trial
    t = time.perf_counter()
    retrain = [*pin, sys.executable, "-m", "autorl.cli", "retrain", name, "--trial", str(best.number)]
    retrain += ["--train-seeds", str(args.retrain_seeds), "--storage", data["storage"]["url"]]
    retrain += ["--artifacts", str(d / "artifacts"), "--spec", str(path), "--vectorization", "sync"]
    retrain += ["--batch", str(args.retrain_seeds)]  # the fresh seeds train as members of one batch (fp32)
    retrain += ["--figure", str(d / "retrain.html"), "--json"]
    res = subprocess.run(retrain, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"{arm} seed {seed}: autorl retrain failed ({res.returncode}):\n{res.stderr[-2000:]}")
    retrained = json.loads(res.stdout[res.stdout.index("{") :])
    row = {
        "arm": arm,
        "sampler_seed": seed,
        "wall_seconds": wall,
        "retrain_seconds": time.perf_counter() - t,
        "complete": states.count("COMPLETE"),
        "pruned": states.count("PRUNED"),
        "failed": states.count("FAIL"),
        "trials_per_hour": (states.count("COMPLETE") + states.count("PRUNED")) / (wall / 3600.0),
        "best_trial": best.number,
        "best_params": dict(best.params),
        "tuning_value": float(best.value),  # type: ignore[arg-type]
        "best_seed_values": best.user_attrs.get("seed_values"),
        "retrain_mean": float(retrained["mean"]),
        "retrain_rewards": [float(r["test_reward_mean"]) for r in retrained["runs"]],
    }
    row["gap"] = row["retrain_mean"] - row["tuning_value"]
    print(
        f"{arm:>10} sampler seed {seed}: {row['complete']}+{row['pruned']} trials in {wall:.0f} s; best trial "
        f"{best.number} tuning {row['tuning_value']:.1f} → retrained {row['retrain_mean']:.1f} (gap {row['gap']:+.1f})",
        flush=True,
    )
    return row


def _cost(spec: dict[str, Any], root: Path, seeds: int, args: argparse.Namespace) -> dict[str, Any]:
    import optuna

    d = root / f"cost-S{seeds}"
    d.mkdir()
    name = f"seeds-cost-S{seeds}"
    budget = {**spec["budget"], "n_trials": args.cost, "batch": args.batch, "seeds_per_trial": seeds}
    budget.pop("timeout", None)
    sampler = dict(spec.get("sampler") or {"name": "TPESampler"})
    sampler["kwargs"] = {**sampler.get("kwargs", {}), "seed": args.sampler_seeds[0]}
    data = {
        **spec,
        "name": name,
        "budget": budget,
        "sampler": sampler,
        "pruner": {"name": "NopPruner"},
        "evaluation": {**spec.get("evaluation", {}), "test_top_k": 0},
        "storage": {**spec.get("storage", {}), "url": f"sqlite:///{d / 'study.db'}", "artifacts": str(d / "artifacts")},
    }
    path = d / "spec.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    cmd = [sys.executable, "-m", "autorl.cli", "optimize", str(path), "--threads", "1", "--precision", "fp32", "--json"]
    t = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    if res.returncode != 0:
        raise SystemExit(f"S = {seeds}: autorl optimize failed ({res.returncode}):\n{res.stderr[-2000:]}")
    trials = optuna.load_study(study_name=name, storage=data["storage"]["url"]).get_trials(deepcopy=False)
    span = (max(t.datetime_complete for t in trials) - min(t.datetime_start for t in trials)).total_seconds()
    steps = sum(int(t.user_attrs.get("policy_steps", 0)) * seeds for t in trials)
    policy = sum(float(t.user_attrs.get("policy_seconds", 0.0)) for t in trials)
    evals = sum(float(t.user_attrs.get("eval_seconds", 0.0)) for t in trials)
    row = {
        "seeds_per_trial": seeds,
        "trials": len(trials),
        "complete": sum(t.state.name == "COMPLETE" for t in trials),
        "wall_seconds": wall,
        "span_seconds": span,
        "trials_per_hour_span": len(trials) / (span / 3600.0),
        "trials_per_hour_wall": len(trials) / (wall / 3600.0),
        "member_policy_steps": steps,
        "member_steps_per_second_span": steps / span,
        "policy_seconds": policy,
        "eval_seconds": evals,
        "values": [t.value for t in trials],
    }
    print(
        f"S = {seeds}: {len(trials)} trials ({steps} member policy steps) in {wall:.1f} s wall, {span:.1f} s from the "
        f"first trial to the last: {row['trials_per_hour_span']:.0f} trials/h ({row['trials_per_hour_wall']:.0f} over "
        f"the wall), {row['member_steps_per_second_span']:.0f} member steps/s; policy {policy:.1f} s, "
        f"evaluation {evals:.1f} s",
        flush=True,
    )
    return row


def _summary(rows: list[dict[str, Any]], arms: list[str]) -> list[dict[str, Any]]:
    from autorl.stats import welch_detectable_difference, welch_t

    out = []
    base = [r["retrain_mean"] for r in rows if r["arm"] == arms[0]]
    for arm in arms:
        mine = [r for r in rows if r["arm"] == arm]
        scores = [r["retrain_mean"] for r in mine]
        s = {
            "arm": arm,
            "n": len(mine),
            "retrain_mean": float(np.mean(scores)),
            "retrain_sd": float(np.std(scores, ddof=1)) if len(scores) > 1 else None,
            "gap_mean": float(np.mean([r["gap"] for r in mine])),
            "trials_per_hour": float(np.mean([r["trials_per_hour"] for r in mine])),
            "complete_per_study": float(np.mean([r["complete"] for r in mine])),
            "pruned_per_study": float(np.mean([r["pruned"] for r in mine])),
        }
        if arm != arms[0] and len(scores) > 1 and len(base) > 1:
            s["vs_S1_difference"] = s["retrain_mean"] - float(np.mean(base))
            s["vs_S1_welch_p"] = welch_t(scores, base).p_value
            s["vs_S1_detectable"] = welch_detectable_difference(
                float(np.std(scores, ddof=1)), float(np.std(base, ddof=1)), len(scores), len(base)
            )
        out.append(s)
    return out


def _write(out: Path, doc: dict[str, Any], command: str) -> None:
    import plotly.graph_objects as go

    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "COMMAND.txt").write_text(command + "\n")
    fig = go.Figure()
    for arm in doc["arms"]:
        rows = [r for r in doc["rows"] if r["arm"] == arm]
        fig.add_trace(
            go.Box(
                y=[r["retrain_mean"] for r in rows],
                name=arm,
                boxpoints="all",
                text=[f"sampler seed {r['sampler_seed']}" for r in rows],
            )
        )
    fig.update_layout(
        title="Chosen configuration retrained with fresh seeds, held-out test reward (one point per study)",
        yaxis_title="retrained test reward",
    )
    fig.write_html(out / "figure.html", include_plotlyjs="cdn")
    lines = [
        "| arm | studies | retrained test reward (mean ± sd over studies) | tuning-vs-test gap | trials/h "
        "| complete + pruned per study | vs S1 (difference, Welch p, detectable) |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for s in doc["summary"]:
        sd = "" if s["retrain_sd"] is None else f" ± {s['retrain_sd']:.1f}"
        vs = "—"
        if "vs_S1_difference" in s:
            det = s["vs_S1_detectable"]
            vs = f"{s['vs_S1_difference']:+.1f}, p = {s['vs_S1_welch_p']:.2f}, ≥ {det:.1f}" if det else "—"
        lines.append(
            f"| {s['arm']} | {s['n']} | {s['retrain_mean']:.1f}{sd} | {s['gap_mean']:+.1f} | {s['trials_per_hour']:.0f} "
            f"| {s['complete_per_study']:.1f} + {s['pruned_per_study']:.1f} | {vs} |"
        )
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", type=Path, default=Path("studies/hopper.yaml"))
    ap.add_argument("--sampler-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--wall", type=float, default=600.0, help="seconds per study (budget.timeout)")
    ap.add_argument("--batch", type=int, default=6)
    ap.add_argument("--seeds-per-trial", type=int, default=3)
    ap.add_argument("--eval-factor", type=int, default=3)
    ap.add_argument("--retrain-seeds", type=int, default=5)
    ap.add_argument("--lanes", type=int, default=min(2, len(os.sched_getaffinity(0))))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--cost", type=int, default=None, metavar="N", help="measure N trials at S = 1 and S instead")
    args = ap.parse_args()
    if args.batch % args.seeds_per_trial:
        raise SystemExit(f"--batch {args.batch} must be a multiple of --seeds-per-trial {args.seeds_per_trial}")
    sys.path.insert(0, str(HERE))
    from batched import cpu_flags

    from autorl.study import load_spec, prepare_dataset

    spec = load_spec(args.spec)
    prepare_dataset(spec)  # collected once, before any timing
    data = spec.model_dump(mode="json", exclude_none=True)
    data["dataset"]["path"] = str(spec.dataset_path.resolve())
    arms = _arms(args)
    cores = sorted(os.sched_getaffinity(0))[: args.lanes]
    print(f"{cpu_flags()}; {os.cpu_count()} CPUs, lanes on cores {cores}; fp32; 1 torch thread per study; "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    b = data["budget"]
    if args.cost is not None:
        print(f"{args.spec}: {args.cost} trials × {b.get('policy_steps')} policy steps, batch {args.batch}, no pruning")
        with tempfile.TemporaryDirectory(prefix="autorl-seeds-cost-") as tmp:
            rows = [_cost(data, Path(tmp), s, args) for s in (1, args.seeds_per_trial)]
        one, many = rows
        ratio = one["trials_per_hour_span"] / many["trials_per_hour_span"]
        print(
            f"S = {args.seeds_per_trial} costs {ratio:.2f}× S = 1 per trial at K = {args.batch} "
            f"({ratio / args.seeds_per_trial:.2f} of {args.seeds_per_trial} separate trials' cost); "
            f"member steps/s {many['member_steps_per_second_span'] / one['member_steps_per_second_span']:.2f}×"
        )
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            doc = {"cpu": cpu_flags(), "spec": str(args.spec), "batch": args.batch, "rows": rows, "ratio": ratio}
            (args.out / "cost.json").write_text(json.dumps(doc, indent=2) + "\n")
        return
    print(
        f"{args.spec}: {b.get('policy_steps')} policy steps per trial, batch {args.batch}, {args.wall:.0f} s per study"
    )
    jobs = [(arm, cfg, seed) for seed in args.sampler_seeds for arm, cfg in arms.items()]
    # each finished study is appended to OUT/rows.jsonl at once; a rerun with the same --out skips those
    # (an interrupted experiment resumes; the settings must be the same, which COMMAND.txt records)
    log = None if args.out is None else args.out / "rows.jsonl"
    done: dict[tuple[str, int], dict[str, Any]] = {}
    if log is not None and log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            done[(r["arm"], int(r["sampler_seed"]))] = r
        print(f"{log}: {len(done)} studies already finished, skipped")
    with tempfile.TemporaryDirectory(prefix="autorl-seeds-") as tmp:
        root = Path(tmp)
        free = list(cores)
        lock = __import__("threading").Lock()

        def run(job: tuple[str, dict[str, Any], int]) -> dict[str, Any]:
            if (job[0], job[2]) in done:
                return done[(job[0], job[2])]
            with lock:
                core = free.pop(0)
            try:
                row = _job(data, root, job[0], job[1], job[2], args, core)
            finally:
                with lock:
                    free.append(core)
            if log is not None:
                with lock:
                    log.parent.mkdir(parents=True, exist_ok=True)
                    with log.open("a") as f:
                        f.write(json.dumps(row) + "\n")
            return row

        with ThreadPoolExecutor(max_workers=len(cores)) as pool:
            rows = list(pool.map(run, jobs))
    doc = {
        "cpu": cpu_flags(),
        "spec": str(args.spec),
        "wall_per_study": args.wall,
        "batch": args.batch,
        "arms": list(arms),
        "rows": rows,
        "summary": _summary(rows, list(arms)),
    }
    if args.out is not None:
        _write(args.out, doc, "python " + " ".join(sys.argv))
    else:
        print(json.dumps(doc["summary"], indent=2))


if __name__ == "__main__":
    main()
