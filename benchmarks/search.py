"""The head-to-head: autorl against stock PLAS in the same Optuna loop, with ablations (issue 22).

    python benchmarks/search.py --spec studies/hopper.yaml --budget-minutes 30 --seeds 0 1 2 3 4 \\
        --ablation-seeds 3 --out dashboards/results/search-Hopper

Every arm is a real ``autorl optimize`` process pinned to one core for ``--budget-minutes`` (B) of
wall time, on the base spec's data, policy/critic search space, pruner, tuning evaluation and held-out
test protocol, with TPE seeded by the repetition (``--startup`` startup trials). The arms (``ARMS``):

* ``coupled``: stock d3rlpy PLAS per trial at d3rlpy's own defaults: the CVAE trained on D_full at
  lr 1e-4 in a warm-up of 50% of the run, then ``policy_steps`` policy steps; one trial at a time.
* ``coupled-tuned``: the same, also searching what a careful user of stock PLAS tunes: the CVAE
  learning rate (``--coupled-lrs``) and the warm-up fraction (``--warmup-range``).
* ``autorl``: the product as shipped: the base spec's distillation, latent search and batch, at its
  default precision on this machine (recorded).
* ablations, each removing one lever from ``autorl``: ``autorl-no-distill`` (α = 1: the CVAE on
  D_full), ``autorl-no-reuse`` (``storage.reuse_cvae: false``: every trial trains its own CVAE),
  ``autorl-no-batch`` (batch 1) and ``autorl-fixed`` (the CVAE for exactly the coupled arm's
  warm-up steps, no plateau rule).

After B the process gets SIGINT (running trials become FAIL, as with Ctrl-C) and the study is
replayed on the same core: whenever a trial that finished within B became the best by tuning value
(what a user would pick then), its kept policy is evaluated on the held-out test seeds (never seen
by the sampler or the pruner; outside B). That is the anytime curve of the best-so-far trial's test
score, with the policy steps finished by then (a coupled trial's warm-up is not counted).

Metrics (``summarize``), none of which depends on one arm's luck: the random policy's test score and
the reference (the best arm's median final test score) fix targets at 50%, 75% and 90% of the way
from one to the other; each arm's time to each target (a run that never reaches it: "not reached",
> B); the paired speed-up of ``autorl`` over ``coupled-tuned`` (geometric mean over sampler seeds,
95% t-interval on the log ratios; a ratio with an unreached side is a bound and is reported as
one); the speed-up as a function of budget (``coupled-tuned``'s best at B/4, B/2 and B and when
``autorl`` first reached it); each arm's time to its first finished trial; the final test score and
its regret to the best any run found; and one row per lever from the ablations.

Resumable across sessions: each finished (arm, seed) is replayed at once and appended to
``OUT/runs.jsonl`` with its exact spec, the CPU flags, precision and load average; a rerun with
the same ``--out`` skips those, and refuses to add runs on another CPU type than theirs (a task's
arms share one; ``--mixed-cpu`` overrides). ``--report`` runs nothing: it rewrites the outputs from the
runs already in ``runs.jsonl`` and lists what the command would still run. Writes ``search.json``,
``search.md``, ``search.html`` (+ ``.png`` with kaleido) and ``COMMAND.txt`` to ``--out``; the studies
live in ``--work``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from pathlib import Path
from queue import Queue
from typing import Any

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batched import cpu_flags, matmul_peak

ARMS = (
    "coupled",
    "coupled-tuned",
    "autorl",
    "autorl-no-distill",
    "autorl-no-reuse",
    "autorl-no-batch",
    "autorl-fixed",
)
HEADLINE = ("autorl", "coupled-tuned")
"""The arms that get ``--seeds``; the others get the first ``--ablation-seeds`` of them."""
LEVERS = {  # ablation arm → the lever it removes
    "autorl-no-distill": "distillation (top-α D′)",
    "autorl-no-reuse": "reuse (the registry)",
    "autorl-no-batch": "batching (K trials per update)",
    "autorl-fixed": "plateau rule (adaptive stopping)",
}
LEVELS = (0.5, 0.75, 0.9)
FRACTIONS = (0.25, 0.5, 1.0)
AUTORL = str(Path(sys.executable).parent / "autorl")  # the CLI of this environment
COUPLED_LR = 1.0e-4  # d3rlpy PLASConfig's imitator_learning_rate
COUPLED_WARMUP = 0.5  # d3rlpy PLASConfig: warmup_steps 500,000 of its 1,000,000 steps


# -- the arms ----------------------------------------------------------------------------------
def load_base(path: str | Path) -> dict[str, Any]:
    """The base study spec as plain data, its dataset path made absolute (runs live elsewhere)."""
    base = yaml.safe_load(Path(path).read_text())
    ds = dict(base.get("dataset") or {})
    if ds.get("path"):
        ds["path"] = str(Path(ds["path"]).resolve())
    base["dataset"] = ds
    return base


def arm_spec(arm: str, seed: int, base: dict[str, Any], a: argparse.Namespace, run: Path) -> dict[str, Any]:
    """The study spec of one arm and repetition (plain data, written as the run's YAML)."""
    from autorl.study import COUPLED_LATENT_FIELDS

    if arm not in ARMS:
        raise SystemExit(f"--arms: unknown arm {arm!r}; choose from {', '.join(ARMS)}")
    budget = {k: v for k, v in (base.get("budget") or {}).items() if k not in ("n_trials", "timeout", "batch")}
    budget.update({"n_trials": 100_000, "timeout": a.budget_minutes * 60, "batch": 1})
    for k in ("policy_steps", "eval_every", "eval_seeds", "eval_episodes"):
        if getattr(a, k) is not None:
            budget[k] = getattr(a, k)
    evaluation = {**(base.get("evaluation") or {}), "test_top_k": 0}  # the replay tests the choices
    sampler_kwargs = {**((base.get("sampler") or {}).get("kwargs") or {}), "seed": seed}
    if a.startup is not None:
        sampler_kwargs["n_startup_trials"] = a.startup
    spec: dict[str, Any] = {
        "name": f"search-{arm}-s{seed}",
        "task": base["task"],
        "seed": base.get("seed", 0),  # tuning env seeds and PLAS seeds: the same for every arm
        "dataset": base["dataset"],
        "policy": base.get("policy") or {},
        "budget": budget,
        "evaluation": evaluation,
        "sampler": {"name": "TPESampler", "kwargs": sampler_kwargs},
        "pruner": base.get("pruner") or {"name": "MedianPruner"},
        "storage": {
            "url": f"sqlite:///{run / 'study.db'}",
            "artifacts": str(run / "artifacts"),
            "keep_policies": "all",
        },
    }
    latent = dict(base.get("latent") or {})
    if arm.startswith("coupled"):
        network = {k: v for k, v in latent.items() if k in COUPLED_LATENT_FIELDS}
        spec["distill"] = None
        if arm == "coupled":
            spec["latent"] = {**network, "learning_rate": COUPLED_LR}
            spec["coupled"] = {"warmup_fraction": COUPLED_WARMUP}
        else:
            spec["latent"] = {**network, "learning_rate": {"type": "categorical", "choices": list(a.coupled_lrs)}}
            low, high = a.warmup_range
            spec["coupled"] = {"warmup_fraction": {"type": "float", "low": low, "high": high}}
        return spec
    spec["distill"] = base.get("distill") or {}
    spec["budget"]["batch"] = a.batch or int((base.get("budget") or {}).get("batch", 1))
    if arm == "autorl-no-distill":
        latent["alpha"] = 1.0
    elif arm == "autorl-no-reuse":
        spec["storage"]["reuse_cvae"] = False
    elif arm == "autorl-no-batch":
        spec["budget"]["batch"] = 1
    elif arm == "autorl-fixed":
        for k in ("delta", "window", "patience", "max_steps"):
            latent.pop(k, None)
        policy_steps = int(spec["budget"].get("policy_steps") or 5000)
        latent["fixed_steps"] = round(policy_steps * COUPLED_WARMUP / (1 - COUPLED_WARMUP))
    spec["latent"] = latent
    return spec


def same_spec(entry: dict[str, Any], base: dict[str, Any], a: argparse.Namespace) -> bool:
    """Whether a recorded run is the one these arguments ask for (its spec, where it lived aside)."""

    def key(spec: dict[str, Any]) -> dict[str, Any]:  # a checkout elsewhere has the same data at another path
        ds = {k: v for k, v in spec["dataset"].items() if k != "path" or "fingerprint" not in spec["dataset"]}
        return {**spec, "storage": None, "dataset": ds}

    return key(entry["spec"]) == key(arm_spec(entry["arm"], entry["seed"], base, a, Path(a.work) / "_"))


def jobs_of(a: argparse.Namespace) -> list[tuple[str, int]]:
    """(arm, seed) in run order: the headline arms first, seed by seed, so that on two lanes autorl and
    coupled-tuned of one seed run side by side (the same machine and load, even when an experiment is
    resumed in another session on a slower machine); then the others, seed by seed."""
    first = [(arm, s) for s in a.seeds for arm in HEADLINE if arm in a.arms]
    rest = [(arm, s) for s in a.seeds[: a.ablation_seeds] for arm in a.arms if arm not in HEADLINE]
    return first + rest


def check_one_cpu_type(runs: list[dict[str, Any]], cpu: str, ledger: Path) -> None:
    """Refuse to add runs on a CPU type other than the recorded runs' (a task's arms share one)."""
    other = sorted({r["cpu"] for r in runs if r.get("cpu") and r["cpu"] != cpu})
    if other:
        raise SystemExit(
            f"{ledger}: its runs ran on {' / '.join(other)}, this machine is {cpu}; resume on that CPU type, "
            "use another --out, or pass --mixed-cpu to mix them (compare within pairs only)"
        )


# -- one run: the study for B, then its replay ---------------------------------------------------
def arm_process_setup(core: int | None) -> None:
    """In an arm's process before exec: pin it to ``core``, and let it take Ctrl-C.

    A benchmark started in the background by a shell without job control (``nohup … &``) inherits
    SIGINT ignored, and so would every ``autorl optimize`` it starts: the SIGINT at B would then do
    nothing and the run would go on until the SIGKILL 120 s later. Restoring the default lets the
    child's Python install its KeyboardInterrupt handler, so the study stops as after Ctrl-C.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if core is not None:
        os.sched_setaffinity(0, {core})


def run_arm(arm: str, seed: int, core: int | None, base: dict[str, Any], a: argparse.Namespace) -> dict[str, Any]:
    """One ``autorl optimize`` process for B, SIGINT, then the replay (same core); the run's entry."""
    import shutil

    run = Path(a.work) / f"{arm}-s{seed}"
    if run.exists():  # an interrupted earlier attempt: start the arm again from nothing
        shutil.rmtree(run)
    run.mkdir(parents=True)
    spec = arm_spec(arm, seed, base, a, run)
    (run / "spec.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}

    def pin() -> None:
        arm_process_setup(core)

    budget = a.budget_minutes * 60
    load_before = os.getloadavg()
    started = datetime.now(UTC)
    t0 = time.monotonic()
    with open(run / "optimize.log", "wb") as log:
        proc = subprocess.Popen(
            [AUTORL, "optimize", str(run / "spec.yaml"), "--threads", "1"],
            stdout=log, stderr=subprocess.STDOUT, env=env, preexec_fn=pin, start_new_session=True,
        )  # fmt: skip
        try:
            proc.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    record = {
        "arm": arm,
        "seed": seed,
        "core": core,
        "started": started.isoformat(),
        "wall_seconds": time.monotonic() - t0,
        "budget_seconds": budget,
        "returncode": proc.returncode,
        "load_average": {"before": list(load_before), "after": list(os.getloadavg())},
        "cpu": cpu_flags(),
        "precision": precision_of(spec),
        "spec": spec,
    }
    (run / "run.json").write_text(json.dumps(record, indent=1))
    res = subprocess.run(
        [sys.executable, __file__, "--replay", str(run)], env=env, preexec_fn=pin, capture_output=True, text=True
    )
    if res.returncode != 0:
        raise SystemExit(f"{arm} seed {seed}: the replay failed:\n{res.stderr[-3000:]}")
    entry = {**record, **json.loads((run / "replay.json").read_text())}
    print(
        f"{arm} seed {seed}: {record['wall_seconds']:.0f} s, {entry['trials_finished']} trials, "
        f"final test {entry['final_test_reward']}",
        flush=True,
    )
    return entry


def precision_of(spec: dict[str, Any]) -> str:
    """The arithmetic the arm's policy updates use: stock PLAS and batch 1 are d3rlpy's fp32."""
    from autorl.policy import resolve_precision

    if spec.get("coupled") is not None or int(spec["budget"].get("batch", 1)) == 1:
        return "fp32"
    return resolve_precision(str(spec["budget"].get("precision", "auto")))


def replay(run: Path) -> dict[str, Any]:
    """The best trial over wall time and its held-out test score, trial counts and ledger figures."""
    import optuna

    from autorl.study import compute_report, evaluate_kept_policy, load_spec

    record = json.loads((run / "run.json").read_text())
    spec = load_spec(run / "spec.yaml")
    study = optuna.load_study(study_name=spec.name, storage=spec.storage_url)
    origin = datetime.fromisoformat(record["started"]).replace(tzinfo=None)
    budget = record["budget_seconds"]
    tz_shift = datetime.now() - datetime.now(UTC).replace(tzinfo=None)  # Optuna stores local naive times

    def at(t: Any) -> float:
        return (t - tz_shift - origin).total_seconds()

    finished = [
        t
        for t in study.trials
        if t.datetime_complete is not None
        and t.state.is_finished()
        and t.state != optuna.trial.TrialState.FAIL
        and at(t.datetime_complete) <= budget
    ]
    finished.sort(key=lambda t: t.datetime_complete)
    report = compute_report(spec.storage_url, spec.name)
    numbers = {t.number for t in finished}
    rows = [r.to_dict() for r in report.trials if r.trial_number in numbers]
    steps_of = {r["trial_number"]: int(r["policy_steps"]) for r in rows}
    curve: list[dict[str, Any]] = []
    best, steps = -np.inf, 0
    for t in finished:
        steps += steps_of.get(t.number, 0)
        if t.state != optuna.trial.TrialState.COMPLETE or t.value is None or t.value <= best:
            continue
        best = t.value
        r = evaluate_kept_policy(
            t,
            task=spec.task,
            seeds=spec.evaluation.test_seeds,
            artifact_store=spec.artifacts_dir,
            n_episodes=spec.evaluation.test_episodes,
            vectorization="sync",
        )
        curve.append(
            {
                "seconds": at(t.datetime_complete),
                "policy_steps": steps,
                "trial": t.number,
                "params": t.params,
                "tuning_value": t.value,
                "test_reward": r.reward_mean,
                "test_success": r.success_rate,
            }
        )
    states = [t.state.name for t in finished]
    out = {
        "curve": curve,
        "first_finished_seconds": at(finished[0].datetime_complete) if finished else None,
        "trials_finished": len(finished),
        "trials_complete": states.count("COMPLETE"),
        "trials_pruned": states.count("PRUNED"),
        "policy_steps_total": steps,
        "final_test_reward": curve[-1]["test_reward"] if curve else None,
        "final_test_success": curve[-1]["test_success"] if curve else None,
        "cvae_trainings": sum(1 for r in rows if not r["cvae_reused"] and r["cvae_steps"] > 0),
        "cvae_seconds_total": sum(float(r["cvae_seconds"]) for r in rows),
        "actual_seconds_total": sum(r["actual_seconds"] for r in rows),
        "coupled_equivalent_total": sum(r["coupled_equivalent_seconds"] for r in rows),
        # this core's speed, measured after the run (machines of one CPU model differ up to ~2x)
        "matmul_gflops_fp32": matmul_peak("fp32", threads=1),
    }
    (run / "replay.json").write_text(json.dumps(out, indent=1))
    return out


def random_score(base: dict[str, Any]) -> float:
    """A uniform-random policy on the held-out test protocol (the 0% of the targets)."""
    from autorl.data import resolve_task
    from autorl.study import parse_spec
    from autorl.study.outputs import evaluate_on_seeds

    ev = parse_spec({**base, "name": "random"}).evaluation
    size = resolve_task(base["task"]).action_size
    rng = np.random.default_rng(0)

    def act(x: np.ndarray) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, (len(x), size)).astype(np.float32)

    return float(evaluate_on_seeds(act, base["task"], ev.test_seeds, n_episodes=ev.test_episodes).reward_mean)


# -- the metrics (pure functions of the runs) --------------------------------------------------
def time_to(curve: list[dict[str, Any]], target: float) -> float | None:
    """First wall second at which the best-so-far trial's test score is ≥ ``target`` (None: never)."""
    for p in curve:
        if p["test_reward"] >= target - 1e-12:
            return float(p["seconds"])
    return None


def best_at(curve: list[dict[str, Any]], seconds: float) -> float | None:
    """The best-so-far trial's test score at ``seconds`` (None: no trial had finished)."""
    value = None
    for p in curve:
        if p["seconds"] <= seconds + 1e-9:
            value = float(p["test_reward"])
    return value


def targets(random: float, reference: float) -> dict[str, float]:
    """The 50%, 75% and 90% levels from the random score to the reference."""
    return {f"{round(q * 100)}%": random + q * (reference - random) for q in LEVELS}


def reference_of(runs: list[dict[str, Any]]) -> tuple[float, str]:
    """The best arm's median (over its seeds) final test score, and that arm."""
    medians = {}
    for arm in sorted({r["arm"] for r in runs}):
        finals = [r["final_test_reward"] for r in runs if r["arm"] == arm and r["final_test_reward"] is not None]
        if finals:
            medians[arm] = float(np.median(finals))
    arm = max(medians, key=lambda k: medians[k])
    return medians[arm], arm


def mean_ci(values: list[float | None]) -> dict[str, Any]:
    from autorl.stats import t_interval

    x = [float(v) for v in values if v is not None]
    ci = t_interval(x) if len(x) >= 2 else None
    return {"mean": float(np.mean(x)) if x else None, "ci95": list(ci) if ci else None, "n": len(x)}


def ratio_ci(ratios: list[float], bound: str | None) -> dict[str, Any]:
    """Geometric mean of paired ratios with a 95% t-interval on their logs; ``bound``: the figure is a
    ``lower`` or ``upper`` bound (some pair had a side that never reached the target), or exact."""
    if not ratios:
        return {"geomean": None, "ci95": None, "n": 0, "bound": bound, "excludes_1": False}
    logs = mean_ci([math.log(r) for r in ratios])
    ci = [math.exp(v) for v in logs["ci95"]] if logs["ci95"] else None
    return {
        "geomean": math.exp(logs["mean"]),
        "ci95": ci,
        "n": len(ratios),
        "bound": bound,
        "excludes_1": bool(ci and (ci[0] > 1 or ci[1] < 1)),
        "ratios": ratios,
    }


def paired_speedup(fast: dict[int, float | None], slow: dict[int, float | None], budget: float) -> dict[str, Any]:
    """``slow`` time / ``fast`` time per seed both arms ran. A side that never reached the target counts
    as B, so its ratio is a bound: ``lower`` when only the slow arm missed, ``upper`` when only the fast
    one did; a seed where neither reached it has no ratio."""
    ratios, kinds = [], set()
    for s in sorted(set(fast) & set(slow)):
        f, w = fast[s], slow[s]
        if f is None and w is None:
            continue
        if w is None:
            kinds.add("lower")
        if f is None:
            kinds.add("upper")
        ratios.append((w if w is not None else budget) / max(f if f is not None else budget, 1e-9))
    bound = None if not kinds else kinds.pop() if len(kinds) == 1 else "mixed"
    out = ratio_ci(ratios, bound)
    out["neither_reached"] = sum(1 for s in set(fast) & set(slow) if fast[s] is None and slow[s] is None)
    return out


def summarize(runs: list[dict[str, Any]], random: float, budget: float) -> dict[str, Any]:
    arms = [a for a in ARMS if any(r["arm"] == a for r in runs)]
    by = {a: {r["seed"]: r for r in runs if r["arm"] == a} for a in arms}
    reference, ref_arm = reference_of(runs)
    levels = targets(random, reference)
    best_any = max(r["final_test_reward"] for r in runs if r["final_test_reward"] is not None)
    per_arm: dict[str, Any] = {}
    for arm in arms:
        rs = list(by[arm].values())
        ttt = {}
        for name, level in levels.items():
            times = [time_to(r["curve"], level) for r in rs]
            reached = [t for t in times if t is not None]
            censored = [t if t is not None else math.inf for t in times]
            median = float(np.median(censored))
            ttt[name] = {
                "times": times,
                "reached": f"{len(reached)}/{len(times)}",
                "median": None if math.isinf(median) else median,
                "mean_ci": mean_ci(times) if len(reached) == len(times) else None,
            }
        per_arm[arm] = {
            "seeds": sorted(by[arm]),
            "final_test_reward": mean_ci([r["final_test_reward"] for r in rs]),
            "final_test_success": mean_ci([r["final_test_success"] for r in rs]),
            "regret": mean_ci([best_any - r["final_test_reward"] for r in rs if r["final_test_reward"] is not None]),
            "first_finished_seconds": mean_ci([r["first_finished_seconds"] for r in rs]),
            "trials_finished": mean_ci([r["trials_finished"] for r in rs]),
            "trials_pruned": mean_ci([r["trials_pruned"] for r in rs]),
            "policy_steps_total": mean_ci([r["policy_steps_total"] for r in rs]),
            "cvae_trainings": mean_ci([r["cvae_trainings"] for r in rs]),
            "cvae_seconds_total": mean_ci([r["cvae_seconds_total"] for r in rs]),
            "time_to_target": ttt,
        }
    speedup: dict[str, Any] = {}
    by_budget: list[dict[str, Any]] = []
    if all(a in by for a in HEADLINE):
        au, ct = by["autorl"], by["coupled-tuned"]
        for name, level in levels.items():
            speedup[name] = paired_speedup(
                {s: time_to(r["curve"], level) for s, r in au.items()},
                {s: time_to(r["curve"], level) for s, r in ct.items()},
                budget,
            )
        for frac in FRACTIONS:
            ratios, rows = [], []
            for s in sorted(set(au) & set(ct)):
                level_s = best_at(ct[s]["curve"], frac * budget)
                t_au = time_to(au[s]["curve"], level_s) if level_s is not None else None
                rows.append({"seed": s, "coupled_tuned_best": level_s, "autorl_time": t_au})
                if level_s is not None and t_au is not None:
                    ratios.append(frac * budget / max(t_au, 1e-9))
            by_budget.append({"fraction": frac, "seconds": frac * budget, "per_seed": rows, **ratio_ci(ratios, None)})
    levers = []
    if "autorl" in per_arm:
        full = per_arm["autorl"]
        for arm, lever in LEVERS.items():
            if arm not in per_arm:
                continue
            seeds = sorted(set(by["autorl"]) & set(by[arm]))
            diffs = [
                by["autorl"][s]["final_test_reward"] - by[arm][s]["final_test_reward"]
                for s in seeds
                if by["autorl"][s]["final_test_reward"] is not None and by[arm][s]["final_test_reward"] is not None
            ]
            t90 = "90%"
            levers.append(
                {
                    "lever": lever,
                    "arm": arm,
                    "quality": mean_ci(diffs),  # autorl − ablation, paired by seed
                    "speedup_90": paired_speedup(
                        {s: time_to(by["autorl"][s]["curve"], levels[t90]) for s in seeds},
                        {s: time_to(by[arm][s]["curve"], levels[t90]) for s in seeds},
                        budget,
                    ),
                    "trials_finished": (full["trials_finished"]["mean"], per_arm[arm]["trials_finished"]["mean"]),
                    "cvae_seconds": (full["cvae_seconds_total"]["mean"], per_arm[arm]["cvae_seconds_total"]["mean"]),
                }
            )
    return {
        "budget_seconds": budget,
        "random_score": random,
        "reference": reference,
        "reference_arm": ref_arm,
        "best_any_final": best_any,
        "targets": levels,
        "arms": per_arm,
        "speedup_autorl_vs_coupled_tuned": speedup,
        "speedup_by_budget": by_budget,
        "levers": levers,
    }


# -- outputs -----------------------------------------------------------------------------------
def _f(v: Any, d: int = 1) -> str:
    return "—" if v is None else f"{v:.{d}f}"


def _ci(m: dict[str, Any] | None, d: int = 1) -> str:
    if not m or m.get("mean") is None:
        return "n/a"
    ci = m["ci95"]
    return f"{m['mean']:.{d}f}" + (f" [{ci[0]:.{d}f}, {ci[1]:.{d}f}]" if ci else "")


def _ratio(r: dict[str, Any]) -> str:
    if r.get("geomean") is None:
        return "n/a" + (f" (neither reached it in {r['neither_reached']})" if r.get("neither_reached") else "")
    sign = {"lower": "≥ ", "upper": "≤ ", "mixed": "~ "}.get(r["bound"] or "", "")
    ci = r["ci95"]
    text = f"{sign}{r['geomean']:.2f}×" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "") + f" (n={r['n']})"
    return text + (" (a bound: some side never reached it)" if r["bound"] else "")


def _time(t: dict[str, Any], budget: float) -> str:
    med = t["median"]
    return (f"> {budget:.0f}" if med is None else f"{med:.0f}") + f" ({t['reached']})"


def atomic_write_text(path: Path, text: str) -> None:
    """``path`` replaced whole (temp file + rename): an interrupted write leaves the old file."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def write_outputs(out: Path, summary: dict[str, Any], runs: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    from autorl.report import write_pngs

    out.mkdir(parents=True, exist_ok=True)
    payload = {**meta, "summary": summary, "runs": sorted(runs, key=lambda r: (ARMS.index(r["arm"]), r["seed"]))}
    atomic_write_text(out / "search.json", json.dumps(payload, indent=1))
    s, budget = summary, summary["budget_seconds"]
    names = list(s["targets"])
    lines = [
        f"# The head-to-head on {meta['task']}",
        "",
        f"Budget B = {budget / 60:.0f} min of wall time per arm and sampler seed, one core each; {meta['cpu']}; "
        f"data: {meta['data_summary']}. Random policy {s['random_score']:.1f}; reference (the median final "
        f"test score of `{s['reference_arm']}`) {s['reference']:.1f}; targets "
        + ", ".join(f"{k} = {v:.1f}" for k, v in s["targets"].items())
        + ". Mean [95% t-CI] over sampler seeds; times in seconds, median (runs that reached it).",
        "",
        "| arm | seeds | precision | final test | regret | first trial (s) | trials | "
        + " | ".join(f"time to {k}" for k in names)
        + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(names),
    ]
    precision = {r["arm"]: r["precision"] for r in runs}
    for arm, m in s["arms"].items():
        lines.append(
            f"| `{arm}` | {len(m['seeds'])} | {precision[arm]} | {_ci(m['final_test_reward'])} | {_ci(m['regret'])} | "
            f"{_ci(m['first_finished_seconds'])} | {_ci(m['trials_finished'])} | "
            + " | ".join(_time(m["time_to_target"][k], budget) for k in names)
            + " |"
        )
    if "autorl" in s["arms"]:
        first = s["arms"]["autorl"]["first_finished_seconds"]
        lines += ["", f"autorl's first finished trial: {_ci(first)} s after its process started (CVAEs included)."]
    if s["speedup_autorl_vs_coupled_tuned"]:
        lines += ["", "**autorl against coupled-tuned**, paired by sampler seed (geometric mean [95% CI]):", ""]
        for k, r in s["speedup_autorl_vs_coupled_tuned"].items():
            lines.append(f"- time to the {k} target: {_ratio(r)}")
        lines += ["", "| budget | coupled-tuned's best by then (per seed) | autorl first reached it (s) | speed-up |"]
        lines.append("|---|---|---|---|")
        for b in s["speedup_by_budget"]:
            bests = ", ".join(_f(p["coupled_tuned_best"]) for p in b["per_seed"])
            times = ", ".join(_f(p["autorl_time"], 0) for p in b["per_seed"])
            lines.append(f"| B × {b['fraction']} ({b['seconds']:.0f} s) | {bests} | {times} | {_ratio(b)} |")
    if s["levers"]:
        lines += [
            "",
            "**Where the speed and the quality come from** (autorl against the ablation that removes one lever, paired "
            "by seed):",
            "",
            "| lever | ablation | final test, autorl − ablation | speed-up to 90% | trials (autorl / ablation) | "
            "CVAE seconds (autorl / ablation) |",
            "|---|---|---|---|---|---|",
        ]
        for lv in s["levers"]:
            (ta, tb), (ca, cb) = lv["trials_finished"], lv["cvae_seconds"]
            lines.append(
                f"| {lv['lever']} | `{lv['arm']}` | {_ci(lv['quality'])} | {_ratio(lv['speedup_90'])} | "
                f"{_f(ta)} / {_f(tb)} | {_f(ca, 0)} / {_f(cb, 0)} |"
            )
    lines += [
        "",
        "Every run (the machine's speed is its core's fp32 matmul peak, measured after the run; load averages "
        "before → after):",
        "",
        "| arm | seed | started (UTC) | core | GFLOP/s | load | trials (complete + pruned) | final test |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(runs, key=lambda r: (r["started"], ARMS.index(r["arm"]))):
        load = r["load_average"]
        lines.append(
            f"| `{r['arm']}` | {r['seed']} | {r['started'][:16].replace('T', ' ')} | {r['core']} | "
            f"{_f(r.get('matmul_gflops_fp32'), 1)} | {load['before'][0]:.2f} → {load['after'][0]:.2f} | "
            f"{r['trials_finished']} ({r['trials_complete']} + {r['trials_pruned']}) | {_f(r['final_test_reward'])} |"
        )
    lines += ["", "Command:", "", "```", meta["command"], "```", ""]
    atomic_write_text(out / "search.md", "\n".join(lines))
    atomic_write_text(out / "COMMAND.txt", meta["command"] + "\n")
    fig = figure(runs, summary, meta)
    atomic_write_text(out / "search.html", fig.to_html(include_plotlyjs="cdn", full_html=True))
    write_pngs({"search": (fig, out / "search.png")}, width=1100, height=600)  # the HTML is the record


def figure(runs: list[dict[str, Any]], summary: dict[str, Any], meta: dict[str, Any]) -> Any:
    import plotly.colors
    import plotly.graph_objects as go

    budget = summary["budget_seconds"]
    grid = np.linspace(0, budget, 301)
    palette = plotly.colors.qualitative.D3
    fig = go.Figure()
    for i, arm in enumerate(a for a in ARMS if a in summary["arms"]):
        colour = palette[i % len(palette)]
        curves = []
        for r in sorted((r for r in runs if r["arm"] == arm), key=lambda r: r["seed"]):
            y = np.full(grid.shape, np.nan)
            for p in r["curve"]:
                y[grid >= p["seconds"]] = p["test_reward"]
            curves.append(y)
            fig.add_trace(
                go.Scatter(x=grid / 60, y=y, mode="lines", line={"color": colour, "width": 1}, opacity=0.3,
                           name=f"{arm} seed {r['seed']}", legendgroup=arm, showlegend=False)
            )  # fmt: skip
        stack = np.vstack(curves)
        ok = ~np.isnan(stack).any(axis=0)  # the mean where every seed has a finished trial
        mean = np.where(ok, np.nanmean(np.where(np.isnan(stack), 0, stack), axis=0), np.nan)
        fig.add_trace(
            go.Scatter(x=grid / 60, y=mean, mode="lines", line={"color": colour, "width": 3},
                       name=f"{arm} (mean of {len(curves)})", legendgroup=arm)
        )  # fmt: skip
    for name, level in summary["targets"].items():
        fig.add_hline(y=level, line={"dash": "dot", "color": "grey"}, annotation_text=f"{name} target")
    fig.add_hline(y=summary["random_score"], line={"dash": "dash", "color": "black"}, annotation_text="random")
    fig.update_layout(
        title=f"{meta['task']}: the best-so-far trial's held-out test score against wall time (one core per run)",
        xaxis_title="wall time (minutes)",
        yaxis_title="test score of the best trial so far",
        template="plotly_white",
    )
    return fig


def data_summary(base: dict[str, Any]) -> dict[str, Any]:
    from autorl.data import load_dataset

    ds = load_dataset(base["dataset"]["path"])
    return {
        "path": base["dataset"]["path"],
        "episodes": ds.n_episodes,
        "transitions": ds.n_transitions,
        "behaviour": ds.metadata.behaviour_policy,
        "episode_return": {"mean": float(np.mean(ds.episode_returns)), "max": float(np.max(ds.episode_returns))},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--replay", help=argparse.SUPPRESS)  # internal: replay one run directory
    p.add_argument("--spec", default="studies/hopper.yaml", help="the base study: data, space, pruner, evaluation")
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    p.add_argument("--budget-minutes", type=float, default=30.0, help="B: wall time per run")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="sampler seeds of the headline arms")
    p.add_argument("--ablation-seeds", type=int, default=3, help="the other arms run the first N of --seeds")
    p.add_argument("--startup", type=int, default=5, help="TPE startup trials (default: the base spec's)")
    p.add_argument("--batch", type=int, default=None, help="autorl's batch (default: the base spec's)")
    p.add_argument("--coupled-lrs", type=float, nargs="+", default=[1e-4, 1e-3])
    p.add_argument("--warmup-range", type=float, nargs=2, default=[0.2, 0.6], metavar=("LOW", "HIGH"))
    for k in ("policy-steps", "eval-every", "eval-seeds", "eval-episodes"):
        p.add_argument(f"--{k}", type=int, default=None, help="override the base spec's budget")
    p.add_argument(
        "--mixed-cpu",
        action="store_true",
        help="resume runs recorded on another CPU type (the issue's protocol keeps a task on one)",
    )
    p.add_argument(
        "--report",
        action="store_true",
        help="run nothing: write the outputs from the runs in runs.jsonl and list the runs still to do",
    )
    p.add_argument("--lanes", type=int, default=min(2, len(os.sched_getaffinity(0))), help="runs at once, a core each")
    p.add_argument("--work", default="/tmp/autorl-search", help="where the studies live")
    p.add_argument("--out", default=None, help="default dashboards/results/search-<task>")
    a = p.parse_args()
    if a.replay:
        replay(Path(a.replay))
        return
    base = load_base(a.spec)
    out = Path(a.out or f"dashboards/results/search-{base['task'].split('-')[0]}")
    out.mkdir(parents=True, exist_ok=True)
    Path(a.work).mkdir(parents=True, exist_ok=True)
    budget = a.budget_minutes * 60
    ledger = out / "runs.jsonl"
    runs = [json.loads(ln) for ln in ledger.read_text().splitlines() if ln.strip()] if ledger.exists() else []
    runs = [r for r in runs if r["budget_seconds"] == budget and same_spec(r, base, a)]  # others: rerun
    done = {(r["arm"], r["seed"]) for r in runs}
    todo = [j for j in jobs_of(a) if j not in done]
    if todo and a.report:
        print(f"--report: {len(todo)} runs left, not run: " + ", ".join(f"{arm} seed {s}" for arm, s in todo))
        todo = []
    if todo and not a.mixed_cpu:
        check_one_cpu_type(runs, cpu_flags(), ledger)
    cores = sorted(os.sched_getaffinity(0))
    lanes = max(1, min(a.lanes, len(cores)))
    print(f"{cpu_flags()}; {len(todo)} runs to do ({len(done)} done), {lanes} lanes; B = {budget:.0f} s", flush=True)
    free: Queue[int] = Queue()
    for c in cores[:lanes]:
        free.put(c)

    def job(arm: str, seed: int) -> dict[str, Any]:
        core = free.get()
        try:
            entry = run_arm(arm, seed, core if lanes > 1 else None, base, a)
        finally:
            free.put(core)
        with open(ledger, "a", encoding="utf-8") as f:  # one line per run: a cut-short benchmark keeps it
            f.write(json.dumps(entry) + "\n")
        return entry

    with ThreadPoolExecutor(max_workers=lanes) as pool:
        runs += [f.result() for f in [pool.submit(job, arm, s) for arm, s in todo]]
    random = random_score(base)
    summary = summarize(runs, random, budget)
    info = data_summary(base)
    meta = {
        "task": base["task"],
        "base_spec": str(a.spec),
        "cpu": cpu_flags(),
        "precision": {r["arm"]: r["precision"] for r in runs},
        "arm_specs": {arm: arm_spec(arm, a.seeds[0], base, a, Path(a.work) / f"{arm}-s{a.seeds[0]}") for arm in a.arms},
        "data": info,
        "data_summary": f"{info['episodes']} {info['behaviour']} episodes, {info['transitions']} transitions",
        "compute_core_hours": sum(r["wall_seconds"] for r in runs) / 3600,
        "command": "python benchmarks/search.py " + " ".join(shlex.quote(x) for x in sys.argv[1:] if x != "--report"),
        "machine": f"{len(cores)} cores ({os.uname().machine})",
    }
    write_outputs(out, summary, runs, meta)
    print((out / "search.md").read_text())


if __name__ == "__main__":
    main()
