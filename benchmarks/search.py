"""autorl against a coupled PLAS search at an equal wall-clock budget per arm (issue 14).

    python benchmarks/search.py --task FetchReachDense --behaviour ddpg-her --episodes 1000 \\
        --budget-minutes 15 --seeds 0 1 2 --out dashboards/results/search-FetchReachDense

Two arms, the same Optuna sampler (TPE, the repetition's seed), the same policy/critic search
space, the same pruner (``MedianPruner``, 5 startup trials) and the same evaluation protocol,
each a real ``autorl optimize`` process on one core for ``--budget-minutes`` of wall time:

* **autorl**: the registry (each latent key trained once, adaptively, on the distilled subset),
  pruning from the first evaluation, ``--batch`` trials trained at once on the frozen decoder;
* **coupled**: stock d3rlpy PLAS per trial (``coupled: {warmup_fraction: 0.5}``: the CVAE
  trained on D_full in a warm-up as long as the policy phase), one trial at a time; its first
  evaluation, so the pruner's first chance, comes after the warm-up. This is what an
  rl-baselines3-zoo-style Optuna loop over d3rlpy PLAS does.

Each arm keeps every COMPLETE trial's policy. After the budget the arm's process is stopped
(SIGINT: running trials become FAIL, as with Ctrl-C), and the benchmark replays the study:
whenever a trial that finished within the budget became the best by tuning value (what a user
would pick at that moment), its kept policy is re-evaluated on the held-out test seeds (never
seen by the sampler or the pruner; outside the budget). That gives the best trial's *test*
reward as a function of wall time, per arm and repetition.

Targets: per repetition, the coupled arm's final best test reward. Time-to-target is when an
arm's best-trial test reward first reaches it (the coupled arm reaches it by construction);
the speed-up is coupled time / autorl time (an autorl repetition that never reaches it within
the budget is reported as censored, and the ratio as a lower bound ``budget / coupled time``
is not claimed). Repetitions run ``--lanes`` at a time, one core each (``sched_setaffinity``),
the same arm side by side, so the two arms never share the machine.

The ledger check (item 3): the autorl arm's ledger *estimates* what coupled PLAS would have
cost for its trials (``coupled_equivalent_seconds``); the coupled arm *measures* it. Both are
reported per COMPLETE trial of the full policy budget and per finished trial.

Writes ``search.json``, ``search.md``, ``search.html`` (+ ``search.png`` with kaleido) and
``COMMAND.txt`` to ``--out``; the studies live in ``--work`` (resumable: a finished arm is not
rerun).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ARMS = ("autorl", "coupled")
AUTORL = str(Path(sys.executable).parent / "autorl")  # the CLI of this environment

SPACE = {  # the shared policy/critic search space (PolicyConfig fields)
    "actor_learning_rate": {"type": "float", "low": 1.0e-5, "high": 1.0e-3, "log": True},
    "critic_learning_rate": {"type": "float", "low": 1.0e-4, "high": 3.0e-3, "log": True},
    "lam": {"type": "float", "low": 0.5, "high": 1.0},
    "tau": {"type": "float", "low": 0.001, "high": 0.02, "log": True},
}


def arm_spec(arm: str, seed: int, a: argparse.Namespace, work: Path) -> dict[str, Any]:
    """The study spec of one arm and repetition (plain data, written as the run's YAML)."""
    run = work / f"{arm}-s{seed}"
    spec: dict[str, Any] = {
        "name": f"search-{arm}-s{seed}",
        "task": a.task,
        "seed": 0,  # tuning env seeds 0 … eval_seeds − 1 and PLAS seeds: the same for both arms
        "dataset": {"path": str(Path(a.data).resolve())},
        "policy": SPACE,
        "budget": {
            "policy_steps": a.policy_steps,
            "eval_every": a.eval_every,
            "eval_seeds": a.eval_seeds,
            "eval_episodes": a.eval_episodes,
            "n_trials": 100_000,
            "timeout": a.budget_minutes * 60,
            "batch": a.batch if arm == "autorl" else 1,
        },
        "evaluation": {
            "test_seeds": list(range(100, 100 + a.test_seeds)),
            "test_episodes": a.test_episodes,
            "test_top_k": 0,
        },
        "sampler": {"name": "TPESampler", "kwargs": {"seed": seed, "n_startup_trials": a.startup}},
        "pruner": {"name": "MedianPruner", "kwargs": {"n_startup_trials": a.startup, "n_warmup_steps": 0}},
        "storage": {
            "url": f"sqlite:///{run / 'study.db'}",
            "artifacts": str(run / "artifacts"),
            "keep_policies": "all",
        },
    }
    if arm == "autorl":
        spec["distill"] = {"k": a.k}
        spec["latent"] = {
            "delta": {"type": "categorical", "choices": a.deltas} if len(a.deltas) > 1 else a.deltas[0],
            "window": a.window,
            "patience": 2,
            "alpha": 0.5,
            "learning_rate": a.cvae_lr,
            "max_steps": a.cvae_max_steps,
        }
    else:
        spec["distill"] = None
        spec["latent"] = {"learning_rate": a.cvae_lr}
        spec["coupled"] = {"warmup_fraction": 0.5}
    return spec


def run_arm(arm: str, seed: int, core: int | None, a: argparse.Namespace, work: Path) -> dict[str, Any]:
    """One ``autorl optimize`` process for the budget, then SIGINT; returns its timing record."""
    run = work / f"{arm}-s{seed}"
    done = run / "run.json"
    if done.exists():
        return json.loads(done.read_text())
    if run.exists():  # an interrupted earlier attempt: start the arm again from nothing
        import shutil

        shutil.rmtree(run)
    run.mkdir(parents=True)
    spec_path = run / "spec.yaml"
    spec_path.write_text(yaml.safe_dump(arm_spec(arm, seed, a, work), sort_keys=False))
    cmd = [AUTORL, "optimize", str(spec_path)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}

    def pin() -> None:
        if core is not None:
            os.sched_setaffinity(0, {core})

    budget = a.budget_minutes * 60
    started = datetime.now(UTC)
    t0 = time.monotonic()
    with open(run / "optimize.log", "wb") as log:
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, preexec_fn=pin, start_new_session=True
        )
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
    }
    done.write_text(json.dumps(record, indent=1))
    print(f"{arm} seed {seed}: {record['wall_seconds']:.0f} s (rc {proc.returncode})", flush=True)
    return record


def replay(arm: str, seed: int, record: dict[str, Any], a: argparse.Namespace, work: Path) -> dict[str, Any]:
    """The best trial over wall time, its held-out test reward, trial counts and ledger figures."""
    import optuna

    from autorl.study import compute_report, evaluate_kept_policy, load_spec

    run = work / f"{arm}-s{seed}"
    cached = run / "replay.json"
    if cached.exists():
        return json.loads(cached.read_text())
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
    curve: list[dict[str, Any]] = []
    best = -np.inf
    for t in finished:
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
                "trial": t.number,
                "tuning_value": t.value,
                "test_reward": r.reward_mean,
                "test_success": r.success_rate,
            }
        )
    states = [t.state.name for t in finished]
    report = compute_report(spec.storage_url, spec.name)
    numbers = {t.number for t in finished}
    rows = [r.to_dict() for r in report.trials if r.trial_number in numbers]
    full = [r for r in rows if r["state"] == "complete" and r["policy_steps"] >= a.policy_steps]
    out = {
        "arm": arm,
        "seed": seed,
        "curve": curve,
        "trials_finished": len(finished),
        "trials_complete": states.count("COMPLETE"),
        "trials_pruned": states.count("PRUNED"),
        "final_test_reward": curve[-1]["test_reward"] if curve else None,
        "final_test_success": curve[-1]["test_success"] if curve else None,
        "cvae_trainings": sum(1 for r in rows if not r["cvae_reused"] and r["cvae_steps"] > 0),
        "actual_seconds_per_complete": _mean([r["actual_seconds"] for r in full]),
        "coupled_equivalent_per_complete": _mean([r["coupled_equivalent_seconds"] for r in full]),
        "actual_seconds_per_finished": _mean([r["actual_seconds"] for r in rows]),
        "coupled_equivalent_per_finished": _mean([r["coupled_equivalent_seconds"] for r in rows]),
        "actual_seconds_total": sum(r["actual_seconds"] for r in rows),
        "coupled_equivalent_total": sum(r["coupled_equivalent_seconds"] for r in rows),
    }
    cached.write_text(json.dumps(out, indent=1))
    return out


def _mean(x: list[float]) -> float | None:
    return float(np.mean(x)) if x else None


def time_to(curve: list[dict[str, Any]], target: float) -> float | None:
    """First wall second at which the best trial's test reward is ≥ ``target`` (None: never)."""
    for p in curve:
        if p["test_reward"] >= target - 1e-12:
            return float(p["seconds"])
    return None


def summarize(results: dict[tuple[str, int], dict[str, Any]], seeds: list[int], budget: float) -> dict[str, Any]:
    from autorl.stats import t_interval

    per_seed = []
    for s in seeds:
        au, co = results[("autorl", s)], results[("coupled", s)]
        target = co["final_test_reward"]
        t_co = time_to(co["curve"], target) if target is not None else None
        t_au = time_to(au["curve"], target) if target is not None else None
        per_seed.append(
            {
                "seed": s,
                "target": target,
                "coupled_time_to_target": t_co,
                "autorl_time_to_target": t_au,
                "speedup": (t_co / t_au) if (t_co and t_au) else None,
                "autorl_final_test_reward": au["final_test_reward"],
                "coupled_final_test_reward": co["final_test_reward"],
                "autorl_final_test_success": au["final_test_success"],
                "coupled_final_test_success": co["final_test_success"],
                "difference": (au["final_test_reward"] - co["final_test_reward"])
                if au["final_test_reward"] is not None and target is not None
                else None,
                "autorl_trials": au["trials_finished"],
                "coupled_trials": co["trials_finished"],
            }
        )

    def mean_ci(values: list[Any]) -> dict[str, Any]:
        x = [v for v in values if v is not None]
        ci = t_interval(x) if len(x) >= 2 else None
        return {"mean": float(np.mean(x)) if x else None, "ci95": list(ci) if ci else None, "n": len(x)}

    def agg(key: str) -> dict[str, Any]:
        return mean_ci([r[key] for r in per_seed])

    def arm_agg(arm: str, key: str) -> dict[str, Any]:
        return mean_ci([results[(arm, s)][key] for s in seeds])

    reached = sum(1 for r in per_seed if r["autorl_time_to_target"] is not None)
    return {
        "per_seed": per_seed,
        "speedup": agg("speedup"),
        "autorl_reached_target": f"{reached}/{len(per_seed)}",
        "difference": agg("difference"),
        "autorl_final_test_reward": agg("autorl_final_test_reward"),
        "coupled_final_test_reward": agg("coupled_final_test_reward"),
        "autorl_final_test_success": agg("autorl_final_test_success"),
        "coupled_final_test_success": agg("coupled_final_test_success"),
        "trials": {arm: arm_agg(arm, "trials_finished") for arm in ARMS},
        "trials_complete": {arm: arm_agg(arm, "trials_complete") for arm in ARMS},
        "trials_pruned": {arm: arm_agg(arm, "trials_pruned") for arm in ARMS},
        "ledger": {
            "estimated_coupled_seconds_per_complete": arm_agg("autorl", "coupled_equivalent_per_complete"),
            "measured_coupled_seconds_per_complete": arm_agg("coupled", "actual_seconds_per_complete"),
            "autorl_actual_seconds_per_complete": arm_agg("autorl", "actual_seconds_per_complete"),
            "estimated_coupled_seconds_per_finished": arm_agg("autorl", "coupled_equivalent_per_finished"),
        },
        "budget_seconds": budget,
    }


def _fmt(d: dict[str, Any], digits: int = 2) -> str:
    if d["mean"] is None:
        return "n/a"
    ci = d["ci95"]
    return f"{d['mean']:.{digits}f}" + (f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else "")


def atomic_write_text(path: Path, text: str) -> None:
    """``path`` replaced whole (temp file + rename): an interrupted write leaves the old file."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def write_outputs(
    out: Path, summary: dict[str, Any], results: dict[tuple[str, int], dict[str, Any]], meta: dict[str, Any]
) -> None:
    from autorl.report import write_pngs

    out.mkdir(parents=True, exist_ok=True)
    payload = {**meta, "summary": summary, "runs": [results[k] for k in sorted(results)]}
    atomic_write_text(out / "search.json", json.dumps(payload, indent=1))
    s, led = summary, summary["ledger"]
    lines = [
        f"# autorl vs coupled PLAS search: {meta['task']}",
        "",
        f"Budget {s['budget_seconds'] / 60:.0f} min of wall time per arm and repetition, one core each; "
        f"{len(s['per_seed'])} TPE seeds; {meta['policy_steps']} policy steps per trial, evaluation every "
        f"{meta['eval_every']} ({meta['eval_seeds']} seeds × {meta['eval_episodes']} episodes); test: "
        f"{meta['test_seeds']} held-out seeds × {meta['test_episodes']} episodes. Data: {meta['data_summary']}.",
        "",
        "Mean [95% t-CI] over seeds.",
        "",
        "| | autorl | coupled |",
        "|---|---|---|",
        f"| best trial's test reward at the budget | {_fmt(s['autorl_final_test_reward'])} | "
        f"{_fmt(s['coupled_final_test_reward'])} |",
        f"| its test success rate | {_fmt(s['autorl_final_test_success'])} | {_fmt(s['coupled_final_test_success'])} |",
        f"| trials finished (complete + pruned) | {_fmt(s['trials']['autorl'], 1)} | "
        f"{_fmt(s['trials']['coupled'], 1)} |",
        f"| of which pruned | {_fmt(s['trials_pruned']['autorl'], 1)} | {_fmt(s['trials_pruned']['coupled'], 1)} |",
        f"| seconds per complete trial (ledger, actual) | {_fmt(led['autorl_actual_seconds_per_complete'], 1)} | "
        f"{_fmt(led['measured_coupled_seconds_per_complete'], 1)} |",
        "",
        f"- **Test-reward difference at the full budget** (autorl − coupled): {_fmt(s['difference'], 3)}",
        f"- **Speed-up in time to the coupled arm's final best**: {_fmt(s['speedup'])}× "
        f"(autorl reached it in {s['autorl_reached_target']} repetitions)",
        f"- **Ledger check**: the autorl arm's estimate of coupled PLAS per complete trial "
        f"{_fmt(led['estimated_coupled_seconds_per_complete'], 1)} s vs the coupled arm's measured "
        f"{_fmt(led['measured_coupled_seconds_per_complete'], 1)} s",
        "",
        "| seed | target (coupled final best) | coupled time to it (s) | autorl time to it (s) | speed-up | "
        "autorl final | coupled final | autorl trials | coupled trials |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in s["per_seed"]:

        def f(v: Any, d: int = 1) -> str:
            return "—" if v is None else f"{v:.{d}f}"

        lines.append(
            f"| {r['seed']} | {f(r['target'], 3)} | {f(r['coupled_time_to_target'])} | "
            f"{f(r['autorl_time_to_target'])} | {f(r['speedup'], 2)} | {f(r['autorl_final_test_reward'], 3)} | "
            f"{f(r['coupled_final_test_reward'], 3)} | {r['autorl_trials']} | {r['coupled_trials']} |"
        )
    lines += ["", "Command:", "", "```", meta["command"], "```", ""]
    atomic_write_text(out / "search.md", "\n".join(lines))
    atomic_write_text(out / "COMMAND.txt", meta["command"] + "\n")
    fig = figure(results, summary, meta)
    atomic_write_text(out / "search.html", fig.to_html(include_plotlyjs="cdn", full_html=True))
    write_pngs({"search": (fig, out / "search.png")}, width=1000, height=560)  # the HTML is the record


def figure(results: dict[tuple[str, int], dict[str, Any]], summary: dict[str, Any], meta: dict[str, Any]) -> Any:
    import plotly.graph_objects as go

    budget = summary["budget_seconds"]
    grid = np.linspace(0, budget, 301)
    colours = {"autorl": "#1f77b4", "coupled": "#d62728"}
    fig = go.Figure()
    for arm in ARMS:
        curves = []
        for (a_, s), r in sorted(results.items()):
            if a_ != arm:
                continue
            y = np.full(grid.shape, np.nan)
            for p in r["curve"]:
                y[grid >= p["seconds"]] = p["test_reward"]
            curves.append(y)
            fig.add_trace(
                go.Scatter(
                    x=grid / 60,
                    y=y,
                    mode="lines",
                    line={"color": colours[arm], "width": 1},
                    opacity=0.35,
                    name=f"{arm} seed {s}",
                    legendgroup=arm,
                    showlegend=False,
                )
            )
        stack = np.vstack(curves)
        ok = ~np.isnan(stack).any(axis=0)
        mean = np.where(ok, np.nanmean(np.where(np.isnan(stack), 0, stack), axis=0), np.nan)
        fig.add_trace(
            go.Scatter(
                x=grid / 60,
                y=mean,
                mode="lines",
                line={"color": colours[arm], "width": 3},
                name=f"{arm} (mean of {len(curves)} seeds)",
                legendgroup=arm,
            )
        )
    fig.update_layout(
        title=f"{meta['task']}: best trial's held-out test reward vs wall time (one core per arm)",
        xaxis_title="wall time (minutes)",
        yaxis_title="test reward of the best trial so far",
        template="plotly_white",
    )
    return fig


def ensure_data(a: argparse.Namespace) -> dict[str, Any]:
    from autorl.data import load_dataset

    path = Path(a.data)
    t0 = time.monotonic()
    collected = False
    if not path.exists():
        cmd = [
            AUTORL,
            "collect",
            "--task",
            a.task,
            "--behaviour",
            a.behaviour,
            "--episodes",
            str(a.episodes),
            "--seed",
            "0",
            "--out",
            str(path),
        ]
        if a.models_dir:
            cmd += ["--models-dir", a.models_dir]
        subprocess.run(cmd, check=True)
        collected = True
    ds = load_dataset(path)
    info = {
        "episodes": ds.n_episodes,
        "transitions": ds.n_transitions,
        "behaviour": ds.metadata.behaviour_policy,
        "success_rate": float(np.mean(ds.episode_success)),
    }
    if collected:
        info["collect_seconds"] = time.monotonic() - t0
    return info


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="FetchReachDense")
    p.add_argument("--data", help="dataset file (collected first if missing); default <work>/data.h5")
    p.add_argument("--behaviour", default="ddpg-her", choices=["ddpg-her", "scripted"])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--models-dir", help="ddpg-her: where the behaviour agents are trained (resumable)")
    p.add_argument("--budget-minutes", type=float, default=15.0)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument(
        "--lanes", type=int, default=min(2, len(os.sched_getaffinity(0))), help="repetitions run at once, one core each"
    )
    p.add_argument("--policy-steps", type=int, default=5000)
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-seeds", type=int, default=5)
    p.add_argument("--eval-episodes", type=int, default=2)
    p.add_argument("--test-seeds", type=int, default=10)
    p.add_argument("--test-episodes", type=int, default=10)
    p.add_argument("--startup", type=int, default=5, help="TPE startup trials and the pruner's startup trials")
    p.add_argument("--batch", type=int, default=8, help="autorl arm: trials trained at once")
    p.add_argument("--k", type=int, default=200, help="autorl arm: distillation clusters")
    p.add_argument("--deltas", type=float, nargs="+", default=[0.03])
    p.add_argument("--window", type=int, default=1000)
    p.add_argument("--cvae-lr", type=float, default=1e-3)
    p.add_argument("--cvae-max-steps", type=int, default=20_000)
    p.add_argument("--work", default="/tmp/autorl-search", help="where the studies live")
    p.add_argument("--out", default=None, help="default dashboards/results/search-<task>")
    a = p.parse_args()
    work = Path(a.work) / a.task
    work.mkdir(parents=True, exist_ok=True)
    a.data = a.data or str(work / "data.h5")
    out = Path(a.out or f"dashboards/results/search-{a.task}")
    data_info = ensure_data(a)
    budget = a.budget_minutes * 60
    lanes = max(1, a.lanes)
    cores = sorted(os.sched_getaffinity(0))
    records: dict[tuple[str, int], dict[str, Any]] = {}
    for arm in ARMS:  # one arm after the other; its repetitions side by side, one core each
        with ThreadPoolExecutor(max_workers=lanes) as pool:
            for i in range(0, len(a.seeds), lanes):
                chunk = a.seeds[i : i + lanes]
                futures = {
                    s: pool.submit(run_arm, arm, s, cores[j % len(cores)] if lanes > 1 else None, a, work)
                    for j, s in enumerate(chunk)
                }
                for s, f in futures.items():
                    records[(arm, s)] = f.result()
    results = {k: replay(k[0], k[1], v, a, work) for k, v in records.items()}
    summary = summarize(results, a.seeds, budget)
    meta = {
        "task": a.task,
        "policy_steps": a.policy_steps,
        "eval_every": a.eval_every,
        "eval_seeds": a.eval_seeds,
        "eval_episodes": a.eval_episodes,
        "test_seeds": a.test_seeds,
        "test_episodes": a.test_episodes,
        "batch": a.batch,
        "space": SPACE,
        "autorl_spec": arm_spec("autorl", a.seeds[0], a, work),
        "coupled_spec": arm_spec("coupled", a.seeds[0], a, work),
        "data": data_info,
        "data_summary": f"{data_info['episodes']} {data_info['behaviour']} episodes, "
        f"{data_info['transitions']} transitions",
        "command": "python benchmarks/search.py " + " ".join(shlex.quote(x) for x in sys.argv[1:]),
        "machine": f"{len(cores)} cores ({os.uname().machine})",
    }
    write_outputs(out, summary, results, meta)
    print((out / "search.md").read_text())


if __name__ == "__main__":
    main()
