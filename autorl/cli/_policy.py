"""``autorl train`` and ``autorl evaluate``: the policy stage's commands."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from autorl.cli._app import app, cli_errors, print_json

JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]
SeedsOpt = Annotated[int, typer.Option("--seeds", help="Evaluation: environment seeds.")]
EpisodesOpt = Annotated[int, typer.Option("--episodes", help="Evaluation: episodes per seed.")]
EvalSeedOpt = Annotated[int, typer.Option("--eval-seed", help="Evaluation: first environment seed.")]
EnvsOpt = Annotated[int | None, typer.Option("--n-envs", help="Evaluation: sub-envs (default: 5 per core).")]
VecOpt = Annotated[str, typer.Option("--vectorization", help="Evaluation: auto | sync | async.")]


def _value(text: str) -> Any:
    """``--param`` values: int, float, true/false/null, else the string itself."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("null", "none"):
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def _params(items: list[str]) -> dict[str, Any]:
    from autorl.errors import SpecError

    out: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise SpecError(f"--param: expected NAME=VALUE (a PolicyConfig field), got {item!r}")
        out[name.strip()] = _value(value)
    return out


def _policy_config(items: list[str]) -> Any:
    from autorl.policy import PolicyConfig

    return PolicyConfig.from_dict(_params(items))


def _evaluation(seeds: int, episodes: int, eval_seed: int, n_envs: int | None, vectorization: str) -> Any:
    from autorl.policy import EvaluationConfig

    return EvaluationConfig(
        n_seeds=seeds,
        n_episodes=episodes,
        seed=eval_seed,
        n_envs=n_envs,
        vectorization=vectorization,  # type: ignore[arg-type]
    )


@app.command()
@cli_errors
def train(
    dataset: Annotated[Path, typer.Option(help="Full dataset D_full (HDF5 from `autorl collect`).")],
    out: Annotated[Path, typer.Option(help="Run directory: checkpoint.zip and train.json go here.")],
    steps: Annotated[int, typer.Option(help="Gradient steps in total (coupled: warm-up included).")],
    cvae: Annotated[
        str | None, typer.Option(help="Registry key of the frozen CVAE (decoupled PLAS; needs --storage/--artifacts).")
    ] = None,
    coupled: Annotated[
        bool, typer.Option("--coupled", help="Train the stock coupled PLAS baseline instead (CVAE in its warm-up).")
    ] = False,
    eval_every: Annotated[int, typer.Option(help="Evaluate every M policy steps (0: only at the end).")] = 0,
    storage: Annotated[str | None, typer.Option(help="Registry database URL (as for `autorl pretrain`).")] = None,
    artifacts: Annotated[str | None, typer.Option(help="Registry artifact store (as for `autorl pretrain`).")] = None,
    warmup_fraction: Annotated[float, typer.Option(help="Coupled: fraction of --steps spent on the CVAE.")] = 0.5,
    param: Annotated[
        list[str] | None,
        typer.Option("--param", help="A PolicyConfig field, NAME=VALUE (repeatable), e.g. actor_learning_rate=3e-4."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of initialisation and batch sampling.")] = 0,
    seeds: SeedsOpt = 10,
    episodes: EpisodesOpt = 10,
    eval_seed: EvalSeedOpt = 0,
    n_envs: EnvsOpt = None,
    vectorization: VecOpt = "auto",
    json_out: JsonOpt = False,
) -> None:
    """Train PLAS on D_full: decoupled on a frozen registry CVAE (--cvae KEY), or the coupled baseline.

    Example: autorl train --dataset reach.h5 --cvae 3f2a… --storage sqlite:///studies/reach.db
    --artifacts studies/artifacts --steps 5000 --eval-every 1000 --out runs/reach --json
    """
    from autorl.cli._data import refuse_overwrite, sqlite_path
    from autorl.data import load_dataset
    from autorl.errors import SpecError
    from autorl.policy import CoupledCVAEConfig, EvaluationResult, train_policy

    if (cvae is None) == (not coupled):
        raise SpecError("give exactly one of --cvae KEY (decoupled PLAS) or --coupled (the baseline)")
    refuse_overwrite(
        {"--out": out},
        {
            "--dataset": dataset,
            "--storage": sqlite_path(storage),
            "--artifacts": None if artifacts is None else Path(artifacts),
        },
    )
    config = _policy_config(param or [])
    evaluation = _evaluation(seeds, episodes, eval_seed, n_envs, vectorization)
    ds = load_dataset(dataset)
    latent: Any
    if cvae is not None:
        if not storage or not artifacts:
            raise SpecError("--cvae needs --storage URL and --artifacts DIR (the registry that holds the CVAE)")
        from autorl.latent import CVAERegistry

        with CVAERegistry(storage, artifacts) as registry:
            latent = registry.load(cvae)
    else:
        latent = CoupledCVAEConfig(warmup_fraction=warmup_fraction)

    def progress(step: int, result: EvaluationResult) -> None:
        if not json_out:
            typer.echo(
                f"step {step}: reward {result.reward_mean:.3f} ± {result.reward_std:.3f}, "
                f"success {result.success_rate:.2f} ({result.seconds:.1f}s)",
                err=True,
            )

    result = train_policy(
        ds,
        latent=latent,
        steps=steps,
        config=config,
        eval_every=eval_every,
        evaluation=evaluation,
        callback=progress,
        out_dir=out,
        seed=seed,
    )
    if json_out:
        print_json(result.to_dict())
        return
    final = result.final_eval
    summary = "" if final is None else f", reward {final.reward_mean:.3f} ± {final.reward_std:.3f}"
    typer.echo(
        f"{result.mode} PLAS: {result.steps} steps in {result.seconds:.1f}s "
        f"(policy {result.policy_seconds:.1f}s, eval {result.eval_seconds:.1f}s){summary}; "
        f"checkpoint {result.checkpoint}"
    )


@app.command()
@cli_errors
def evaluate(
    checkpoint: Annotated[
        Path,
        typer.Argument(
            help="checkpoint.zip from `autorl train`, policy.d3 from `autorl export`, or the directory holding one."
        ),
    ],
    task: Annotated[
        str | None,
        typer.Option(
            help="Task to evaluate on (default: the checkpoint's; a .d3 without its model_card.json needs it)."
        ),
    ] = None,
    seeds: SeedsOpt = 10,
    episodes: EpisodesOpt = 10,
    eval_seed: EvalSeedOpt = 0,
    n_envs: EnvsOpt = None,
    vectorization: VecOpt = "auto",
    json_out: JsonOpt = False,
) -> None:
    """Evaluate a checkpoint or an exported policy: seeds × episodes in a vector env; mean ± std over per-seed means.

    Seeds are --eval-seed … --eval-seed + --seeds − 1 (`autorl test`'s default held-out seeds: --seeds 10 --eval-seed 100).

    Example: autorl evaluate runs/reach/checkpoint.zip --task FetchReachDense --seeds 10 --episodes 10 --json
    """
    from autorl.policy import evaluate_checkpoint

    result = evaluate_checkpoint(
        checkpoint, task=task, evaluation=_evaluation(seeds, episodes, eval_seed, n_envs, vectorization)
    )
    if json_out:
        print_json(result.to_dict())
        return
    typer.echo(
        f"{result.task}: reward {result.reward_mean:.3f} ± {result.reward_std:.3f} over {result.n_seeds} seeds × "
        f"{result.n_episodes} episodes, success {result.success_rate:.2f}, mean length {result.length_mean:.1f} "
        f"({result.seconds:.1f}s)"
    )
