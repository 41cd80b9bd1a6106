"""The same 12-trial search with the registry vs coupled PLAS, side by side in one run.

    python benchmarks/study.py [--trials 12] [--policy-steps 400] [--keys 2]

(a) autorl: a study whose trials share ``--keys`` latent keys through the CVAE registry
    (each trained once, adaptively, on the distilled subset), decoupled PLAS per trial;
(b) coupled: the same trials (same parameters, seeds, policy steps, evaluation) with stock
    d3rlpy PLAS, each warming up its own CVAE for 50% of its steps.
Pruning is off in both so the two runs do identical policy work. Prints wall-time and
CVAE-seconds ratios.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import optuna

from autorl.data import load_dataset
from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig, PolicyEvaluator, train_policy
from autorl.study import compute_report, parse_spec, prepare_dataset, run_study


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--trials", type=int, default=12)
    p.add_argument("--policy-steps", type=int, default=400)
    p.add_argument("--episodes", type=int, default=300)
    a = p.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    root = Path(tempfile.mkdtemp(prefix="autorl-bench-study-"))
    spec = parse_spec(
        {
            "name": "bench",
            "task": "FetchReachDense",
            "dataset": {"path": str(root / "reach.h5"), "collect": {"episodes": a.episodes}},
            "distill": {"k": 200},
            "latent": {
                "delta": {"type": "categorical", "choices": [0.03, 0.1]},
                "window": 200,
                "patience": 2,
                "max_steps": a.policy_steps,
            },
            "policy": {
                "actor_learning_rate": {"type": "float", "low": 1e-5, "high": 1e-3, "log": True},
                "critic_learning_rate": {"type": "float", "low": 1e-4, "high": 3e-3, "log": True},
            },
            "budget": {
                "policy_steps": a.policy_steps,
                "eval_every": a.policy_steps,
                "eval_seeds": 2,
                "eval_episodes": 5,
                "n_trials": a.trials,
            },
            "sampler": {"name": "RandomSampler", "kwargs": {"seed": 0}},
            "pruner": {"name": "NopPruner"},
            "storage": {"url": f"sqlite:///{root / 'bench.db'}", "artifacts": str(root / "artifacts")},
        }
    )
    prepare_dataset(spec, progress=False)
    dataset = load_dataset(spec.dataset_path)
    t0 = time.perf_counter()
    study = run_study(spec, progress=False)
    wall_a = time.perf_counter() - t0
    totals = compute_report(spec.storage_url, "bench").totals

    t0 = time.perf_counter()
    warmup_seconds = 0.0
    evaluation = EvaluationConfig(n_seeds=2, n_episodes=5, seed=spec.seed)
    evaluator = PolicyEvaluator(spec.task, evaluation)  # reused across trials, as the study's workers do
    for trial in study.trials:
        params = {k: v for k, v in trial.params.items() if k not in ("delta", "window", "patience", "alpha")}
        r = train_policy(
            dataset,
            latent=CoupledCVAEConfig(warmup_fraction=0.5),
            steps=2 * a.policy_steps,
            config=PolicyConfig(**params),
            eval_every=a.policy_steps,
            evaluation=evaluation,
            evaluator=evaluator,
            seed=spec.seed,
        )
        warmup_seconds += r.warmup_seconds
    evaluator.close()
    wall_b = time.perf_counter() - t0

    print(
        f"{len(study.trials)} trials × {a.policy_steps} policy steps, FetchReachDense, {dataset.n_transitions} transitions"
    )
    print(
        f"(a) registry: wall {wall_a:7.1f}s  CVAE seconds {totals['cvae_seconds_trained']:6.1f} "
        f"({totals['cvae_trainings']} trainings, {totals['cvae_reuses']} reuses, "
        f"{totals['cvae_steps_trained']} CVAE steps)"
    )
    print(
        f"(b) coupled:  wall {wall_b:7.1f}s  CVAE seconds {warmup_seconds:6.1f} "
        f"({len(study.trials)} warm-ups × {a.policy_steps} steps)"
    )
    print(
        f"wall-time ratio (a)/(b) = {wall_a / wall_b:.3f}   CVAE-seconds ratio (a)/(b) = "
        f"{totals['cvae_seconds_trained'] / warmup_seconds:.3f}"
    )
    print(
        f"ledger's own estimate: actual {totals['actual_seconds']:.1f}s vs coupled-equivalent "
        f"{totals['coupled_equivalent_seconds']:.1f}s"
    )


if __name__ == "__main__":
    main()
