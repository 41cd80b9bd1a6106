"""How good is offline selection with FQE? Measured on real trials, not assumed (issue 15, item 4).

    python benchmarks/ope.py --spec studies/quickstart.yaml --out dashboards/results/ope-FetchReachDense
    python benchmarks/ope.py --spec studies/hopper.yaml --out dashboards/results/ope-Hopper

Runs the spec's study once more with an ``fqe`` objective *and* the simulator beside it
(``objective: {kind: fqe}``, environment evaluation on), so every trial gets both, from the same
policy at the same step:

* its **FQE estimate** (d3rlpy FQE fitted on the held-out split, which no trial trains on:
  initial-state value, and soft-OPC where the data has success): what a user without a
  simulator would rank by;
* its **tuning-seed env reward** (what autorl ranks by with a simulator);
* its **true held-out return**: the kept policy re-evaluated on the test seeds (never seen by the
  sampler), for every COMPLETE trial.

``--rescore STEPS:LR:CRITICS …`` then re-fits FQE with other settings on the *same* kept
policies and the same held-out split (no retraining), so the FQE settings themselves can be
compared (d3rlpy's tutorial: ranking continuous-action policies with FQE "requires some
hyperparameter tuning"); each setting adds a row ``fqe[steps, lr, critics]`` to the tables.

Pruning is off (``NopPruner``) unless ``--keep-pruner``, so the ranking is over trials trained
for the same budget. Reports DOPE's metrics (Fu et al., ICLR 2021) of each score against the
true held-out return: Spearman ρ, regret@1 and regret@3 (raw and normalised by the spread of
true returns), and whether the score's pick is among the true top 3. Writes ``ope.json``,
``ope.md`` and ``COMMAND.txt`` to ``--out``; the study lives in ``--work`` (rerunning resumes it).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np


def _overrides(spec_data: dict[str, Any], args: argparse.Namespace, work: Path) -> dict[str, Any]:
    data = json.loads(json.dumps(spec_data))
    data["name"] = f"ope-{data['name']}"
    data["objective"] = {
        "kind": "fqe",
        "holdout": args.holdout,
        "split_seed": 0,
        "fqe": {"steps": args.fqe_steps, "learning_rate": args.fqe_lr, "n_critics": args.fqe_critics},
    }
    ev = dict(data.get("evaluation") or {})
    ev.update({"test_top_k": args.trials, "test_episodes": args.test_episodes})
    ev["test_seeds"] = list(range(100, 100 + args.test_seeds))
    data["evaluation"] = ev
    data["budget"] = {**data.get("budget", {}), "n_trials": args.trials}
    if not args.keep_pruner:
        data["pruner"] = {"name": "NopPruner"}
    storage = dict(data.get("storage") or {})
    storage.update({"url": f"sqlite:///{work / 'ope.db'}", "artifacts": str(work / "artifacts")})
    storage["keep_policies"] = "all"
    data["storage"] = storage
    return data


def _collect(study: Any) -> list[dict[str, Any]]:
    from optuna.trial import TrialState

    rows = []
    success = (study.user_attrs.get("data") or {}).get("success_term", True)  # Hopper has no success
    for t in study.get_trials(states=(TrialState.COMPLETE,)):
        a = t.user_attrs
        if not isinstance(a.get("test_reward_mean"), (int, float)):
            continue
        rows.append(
            {
                "trial": t.number,
                "fqe_value": float(a["fqe_value"]),
                "soft_opc": None if a.get("soft_opc") is None else float(a["soft_opc"]),
                "env_reward": float(a["env_reward"]),
                "test_reward": float(a["test_reward_mean"]),
                "test_success": a.get("test_success_rate") if success else None,
                "ope_seconds": float(a.get("ope_seconds") or 0.0),
                "params": t.params,
            }
        )
    return rows


def _rescore(study: Any, spec: Any, rows: list[dict[str, Any]], settings: list[str]) -> dict[str, str]:
    """Re-fit FQE with each ``STEPS:LR:CRITICS`` on every row's kept policy; adds ``rows[i][key]``."""
    from autorl.policy import OPEConfig, fqe_score
    from autorl.run import DatasetCache
    from autorl.study import load_kept_policy

    heldout = DatasetCache().heldout(spec.dataset_ref)
    replay = heldout.to_d3rlpy()
    trials = {t.number: t for t in study.get_trials()}
    labels = {}
    for setting in settings:
        steps, lr, critics = setting.split(":")
        cfg = OPEConfig(steps=int(steps), learning_rate=float(lr), n_critics=int(critics))
        key = f"fqe[{cfg.steps}, {cfg.learning_rate:g}, {cfg.n_critics}]"
        labels[key] = f"FQE refitted: {cfg.steps} steps, lr {cfg.learning_rate:g}, {cfg.n_critics} critic(s)"
        for r in rows:
            if key in r:
                continue
            learner = load_kept_policy(trials[r["trial"]], artifact_store=spec.artifacts_dir)
            est = fqe_score(learner.predict, heldout, cfg, replay=replay)
            r[key] = est.value
            r[f"{key} seconds"] = est.seconds
            print(f"trial {r['trial']}: {key} = {est.value:.4f} ({est.seconds:.1f}s)", flush=True)
    return labels


def _quality(rows: list[dict[str, Any]], key: str) -> dict[str, Any] | None:
    from autorl.stats import selection_quality

    pairs = [(r[key], r["test_reward"]) for r in rows if r.get(key) is not None]
    if len(pairs) < 3:
        return None
    s, t = zip(*pairs, strict=True)
    q = selection_quality(s, t)
    return {
        "n": q.n,
        "spearman_rho": q.spearman.rho,
        "spearman_p": q.spearman.p_value,
        "regret_at_1": q.regret_at_1,
        "regret_at_3": q.regret_at_3,
        "normalized_regret_at_1": q.normalized_regret_at_1,
        "normalized_regret_at_3": q.normalized_regret_at_3,
        "top1_in_true_top3": q.top1_in_true_top3,
    }


LABELS = {
    "fqe_value": "FQE initial-state value (held-out split; no simulator)",
    "soft_opc": "soft-OPC of the same FQE",
    "env_reward": "env reward on the tuning seeds (simulator; autorl's default)",
}


def _markdown(result: dict[str, Any]) -> str:
    lines = [
        f"# Off-policy selection quality: {result['task']}",
        "",
        f"{result['n_trials']} COMPLETE trials of `{result['spec']}` (the same trials for every row); truth = each "
        f"trial's kept policy on test seeds {result['test_seeds'][0]}–{result['test_seeds'][-1]} × "
        f"{result['test_episodes']} episodes. True held-out returns span {result['truth_min']:.3f} … "
        f"{result['truth_max']:.3f} (spread {result['truth_max'] - result['truth_min']:.3f}).",
        "",
        "| score | n | Spearman ρ (p) | regret@1 | regret@3 | norm. regret@1 | norm. regret@3 | pick in true top 3 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    labels = {**LABELS, **result.get("rescore_labels", {})}
    for key, q in result["quality"].items():
        if q is None:
            lines.append(f"| {labels[key]} | – | not available | | | | | |")
            continue
        lines.append(
            f"| {labels[key]} | {q['n']} | {q['spearman_rho']:+.2f} ({q['spearman_p']:.2g}) | {q['regret_at_1']:.3f} | "
            f"{q['regret_at_3']:.3f} | {q['normalized_regret_at_1']:.2f} | {q['normalized_regret_at_3']:.2f} | "
            f"{'yes' if q['top1_in_true_top3'] else 'no'} |"
        )
    lines += [
        "",
        f"FQE: {result['fqe']['steps']} steps, lr {result['fqe']['learning_rate']}, n_critics "
        f"{result['fqe']['n_critics']}, on {result['holdout']:.0%} of the episodes held out; "
        f"{result['ope_seconds_per_estimate']:.1f} s per estimate. Study wall time {result['wall_seconds'] / 60:.1f} min.",
        "",
        "| trial | FQE value | soft-OPC | env reward (tuning) | test reward | test success |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(result["trials"], key=lambda r: -r["test_reward"]):
        soft = "–" if r["soft_opc"] is None else f"{r['soft_opc']:.4f}"
        succ = "–" if r["test_success"] is None else f"{r['test_success']:.2f}"
        lines.append(
            f"| {r['trial']} | {r['fqe_value']:.4f} | {soft} | {r['env_reward']:.3f} | {r['test_reward']:.3f} | {succ} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spec", required=True, type=Path, help="the study spec whose trials are measured")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--work", type=Path, default=None, help="study database and artifacts (default: <out>/work)")
    p.add_argument("--trials", type=int, default=16)
    p.add_argument("--holdout", type=float, default=0.2)
    p.add_argument("--fqe-steps", type=int, default=2000)
    p.add_argument("--fqe-lr", type=float, default=1e-4)
    p.add_argument("--fqe-critics", type=int, default=1)
    p.add_argument("--test-seeds", type=int, default=10)
    p.add_argument("--test-episodes", type=int, default=10)
    p.add_argument("--keep-pruner", action="store_true", help="keep the spec's pruner (default: NopPruner)")
    p.add_argument(
        "--rescore", nargs="*", default=[], metavar="STEPS:LR:CRITICS", help="re-fit FQE on the kept policies"
    )
    args = p.parse_args(argv)

    import yaml

    from autorl.study import parse_spec, run_study

    work = (args.work or args.out / "work").resolve()
    work.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load(Path(args.spec).read_text(encoding="utf-8"))  # parse_spec names what is wrong in it
    spec = parse_spec(_overrides(data, args, work), source=str(args.spec), base_dir=".")
    previous = args.out / "ope.json"
    if args.rescore and previous.is_file() and (work / "ope.db").is_file():  # the trials exist: only re-fit FQE
        import optuna

        study = optuna.load_study(study_name=spec.name, storage=spec.storage_url)
        wall = float(json.loads(previous.read_text())["wall_seconds"])
    else:
        t0 = time.perf_counter()
        study = run_study(spec, progress=True, log=lambda m: print(m, flush=True))
        wall = time.perf_counter() - t0
    rows = _collect(study)
    if len(rows) < 3:
        print(f"only {len(rows)} tested COMPLETE trials: nothing to rank", file=sys.stderr)
        return 1
    labels = _rescore(study, spec, rows, args.rescore)
    truth = np.asarray([r["test_reward"] for r in rows])
    ope = [r["ope_seconds"] for r in rows]
    evals = max(1, int(spec.budget.resolved("policy_steps")) // int(spec.budget.resolved("eval_every")))
    result = {
        "task": spec.task,
        "spec": str(args.spec),
        "generated": datetime.now(UTC).isoformat(timespec="seconds"),
        "n_trials": len(rows),
        "holdout": args.holdout,
        "fqe": spec.objective.fqe.to_dict(),
        "test_seeds": spec.evaluation.test_seeds,
        "test_episodes": spec.evaluation.test_episodes,
        "truth_min": float(truth.min()),
        "truth_max": float(truth.max()),
        "wall_seconds": wall,
        "ope_seconds_per_estimate": float(np.mean(ope)) / evals,
        "quality": {k: _quality(rows, k) for k in ("fqe_value", "soft_opc", *labels, "env_reward")},
        "rescore_labels": labels,
        "trials": rows,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ope.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "ope.md").write_text(_markdown(result))
    cmd = " ".join(shlex.quote(a) for a in ["python", "benchmarks/ope.py", *(argv or sys.argv[1:])])
    (args.out / "COMMAND.txt").write_text(cmd + "\n")
    print(_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
