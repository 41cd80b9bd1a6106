"""``autorl test | export | retrain``: what a finished study leaves behind.

Each command opens the study, takes its spec from the study's stored ``spec`` user attr (what
``autorl optimize`` records; its storage URL is the ``--storage`` given here, its artifact root
``--artifacts`` when given) or from ``--spec FILE`` (:func:`autorl.study.open_study`), and calls one function of
:mod:`autorl.study.outputs._heldout`, :mod:`autorl.study.outputs._export` or :mod:`autorl.study.outputs._retrain`
(and :mod:`autorl.study.outputs._notes` for the dashboard note).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any

import typer

from autorl.cli._app import app, cli_errors, print_json
from autorl.study import open_study

StorageOpt = Annotated[str, typer.Option(help="SQLAlchemy URL of the study database.")]
ArtifactsOpt = Annotated[
    Path | None, typer.Option(help="Artifact store root (default: the study spec's storage.artifacts).")
]
SpecOpt = Annotated[
    Path | None,
    typer.Option("--spec", help="The study's YAML spec (default: the spec the study stored when it was created)."),
]
SeedsOpt = Annotated[
    str | None,
    typer.Option(
        "--seeds",
        help="Held-out test seeds, e.g. 100,101,102 or 100-109 (default: the spec's evaluation.test_seeds, else 100-109).",
    ),
]
EpisodesOpt = Annotated[int, typer.Option("--episodes", help="Test episodes per seed.")]
VecOpt = Annotated[str, typer.Option("--vectorization", help="Evaluation: auto | sync | async.")]
EnvsOpt = Annotated[int | None, typer.Option("--n-envs", help="Evaluation: sub-envs (default: 5 per core).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]
DEFAULT_STORAGE = "sqlite:///studies/quickstart.db"


def parse_seeds(text: str | None) -> tuple[int, ...] | None:
    """``100,101,105`` or ``100-109`` (or both, comma-separated) → seeds; None stays None.

    Raises:
        SpecError: ``--seeds: expected integers or ranges like 100-109, got 'x'``.
    """
    from autorl.errors import SpecError

    if text is None:
        return None
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        lo, dash, hi = part.partition("-")
        try:
            if dash:
                first, last = int(lo), int(hi)
                if last < first:
                    raise ValueError
                seeds.extend(range(first, last + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise SpecError(f"--seeds: expected integers or ranges like 100-109, got {part!r}") from None
    return tuple(seeds)


def _vectorization(value: str) -> Any:
    from autorl.errors import SpecError

    if value not in ("auto", "sync", "async"):
        raise SpecError(f"--vectorization: must be auto, sync or async, got {value!r}")
    return value


@app.command("test")
@cli_errors
def held_out_test(
    study: Annotated[str, typer.Argument(help="Study name.")],
    top_k: Annotated[int, typer.Option("--top-k", help="Test the k best COMPLETE trials (their kept policies).")] = 5,
    seeds: SeedsOpt = None,
    episodes: EpisodesOpt = 10,
    storage: StorageOpt = DEFAULT_STORAGE,
    artifacts: ArtifactsOpt = None,
    spec: SpecOpt = None,
    vectorization: VecOpt = "auto",
    n_envs: EnvsOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Re-evaluate the top trials' kept policies on held-out test seeds (disjoint from the tuning seeds).

    Stores test_reward_mean/std, test_success_rate and test_seeds on each trial and refreshes
    the study's dashboard note.

    Example: autorl test quickstart --top-k 5 --seeds 100-109 --storage sqlite:///studies/quickstart.db
    """
    from autorl.study.outputs import annotate_study, summarize_tests, test_trials

    s, sp = open_study(study, storage=storage, artifacts=artifacts, spec_file=spec)
    results = test_trials(
        s,
        sp,
        top_k=top_k,
        seeds=parse_seeds(seeds),
        n_episodes=episodes,
        progress=not json_out,
        vectorization=_vectorization(vectorization),
        n_envs=n_envs,
        seeds_field="--seeds",
    )
    annotate_study(s, storage_url=storage, top_k=top_k)
    summary = summarize_tests(s)
    if json_out:
        print_json({"tested": [r.to_dict() for r in results], **summary.to_dict()})
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"study {study}: tuning vs held-out test seeds")
    for col in ("trial", "tuning", "test", "gap", "test success"):
        table.add_column(col)
    for r in results:
        table.add_row(
            str(r.trial),
            f"{r.tuning_value:.3f}",
            f"{r.result.reward_mean:.3f} ± {r.result.reward_std:.3f}",
            f"{r.gap:+.3f}",
            f"{r.result.success_rate:.2f}",
        )
    Console().print(table)
    seeds_used = results[0].result.seeds if results else ()
    typer.echo(f"test seeds {', '.join(map(str, seeds_used))} × {episodes} episodes")
    chosen = next((r for r in summary.rows if r.trial == summary.best_on_tuning), None)
    if chosen is not None:  # the trial tuning picks; picking by test score would tune on the test seeds
        typer.echo(
            f"test score of the tuning-chosen trial {chosen.trial}: {chosen.test_reward_mean:.3f} "
            f"(tuning {chosen.tuning_value:.3f})"
        )


@app.command("export")
@cli_errors
def export_command(
    study: Annotated[str, typer.Argument(help="Study name.")],
    out: Annotated[
        Path, typer.Option("--out", help="Directory to write policy.d3, cvae.pt, cvae.json, model_card.json.")
    ],
    trial: Annotated[int | None, typer.Option("--trial", help="The trial to export (a COMPLETE one).")] = None,
    best: Annotated[bool, typer.Option("--best", help="Export the study's best trial (by its tuning score).")] = False,
    force: Annotated[bool, typer.Option("--force", help="Write into a non-empty --out directory.")] = False,
    all_seeds: Annotated[
        bool,
        typer.Option(
            "--all-seeds", help="A trial of several training seeds: export each seed's policy into --out/seed-<j>/."
        ),
    ] = False,
    member: Annotated[
        int | None,
        typer.Option(
            "--member", help="A trial of several training seeds: export this seed member (default: the best-tuned)."
        ),
    ] = None,
    storage: StorageOpt = DEFAULT_STORAGE,
    artifacts: ArtifactsOpt = None,
    spec: SpecOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Export a trial: its policy (d3rlpy's .d3), its CVAE weights and a model card.

    A trial of several training seeds exports the seed with the best tuning score (the card lists
    every seed's scores); --all-seeds exports each one.

    `autorl evaluate DIR/policy.d3` evaluates the export; d3rlpy.load_learnable loads it.

    Example: autorl export quickstart --best --out exports/quickstart-best
    """
    from autorl.cli._data import refuse_overwrite, sqlite_path
    from autorl.study.outputs import export_trial

    refuse_overwrite({"--out": out}, {"--storage": sqlite_path(storage), "--artifacts": artifacts, "--spec": spec})
    s, sp = open_study(study, storage=storage, artifacts=artifacts, spec_file=spec)
    refuse_overwrite({"--out": out}, {"the artifact store": sp.artifacts_dir})
    path = export_trial(s, sp, trial=trial, best=best, out_dir=out, force=force, member=member, all_seeds=all_seeds)
    import json

    if all_seeds:
        dirs = sorted(p for p in path.iterdir() if p.is_dir() and p.name.startswith("seed-"))
        if json_out:
            cards = {d.name: json.loads((d / "model_card.json").read_text(encoding="utf-8")) for d in dirs}
            print_json({"out_dir": str(path), "model_cards": cards})
            return
        typer.echo(f"wrote {len(dirs)} seeds' policy.d3, cvae.pt, cvae.json and model_card.json in {path}/seed-*/")
        return
    card = (path / "model_card.json").read_text(encoding="utf-8")
    if json_out:
        print_json({"out_dir": str(path), "model_card": json.loads(card)})
        return
    typer.echo(f"wrote {path}/policy.d3, cvae.pt, cvae.json and model_card.json")


@app.command("retrain")
@cli_errors
def retrain_command(
    study: Annotated[str, typer.Argument(help="Study name.")],
    trial: Annotated[int, typer.Option("--trial", help="The COMPLETE trial whose run to retrain.")],
    train_seeds: Annotated[int, typer.Option("--train-seeds", help="Fresh training seeds (runs).")] = 5,
    workers: Annotated[int, typer.Option("--workers", help="Processes running the seeds in parallel.")] = 1,
    batch: Annotated[
        int, typer.Option("--batch", help="Seeds trained at once as members of one batch, in this process (fp32).")
    ] = 1,
    seeds: SeedsOpt = None,
    episodes: EpisodesOpt = 10,
    figure: Annotated[
        Path | None,
        typer.Option("--figure", help="HTML figure to write (default: dashboards/retrain-<study>-<trial>.html)."),
    ] = None,
    storage: StorageOpt = DEFAULT_STORAGE,
    artifacts: ArtifactsOpt = None,
    spec: SpecOpt = None,
    vectorization: VecOpt = "auto",
    json_out: JsonOpt = False,
) -> None:
    """Rerun a trial's exact run with fresh training seeds (same registry CVAE), tested on held-out seeds.

    Reports the mean test reward ± 95% t-interval next to the score the study reported, stores
    retrain_* attrs on the trial and writes a plotly figure.

    Example: autorl retrain quickstart --trial 3 --train-seeds 5 --workers 2  (or --batch 5: one process)
    """
    from autorl.report import write_retrain_figure
    from autorl.study.outputs import annotate_study, retrain_trial

    s, sp = open_study(study, storage=storage, artifacts=artifacts, spec_file=spec)
    log = None if json_out else (lambda m: typer.echo(m, err=True))
    result = retrain_trial(
        s,
        sp,
        trial=trial,
        train_seeds=train_seeds,
        workers=workers,
        batch=batch,
        seeds=parse_seeds(seeds),
        n_episodes=episodes,
        vectorization=_vectorization(vectorization),
        log=log,
        seeds_field="--seeds",
    )
    annotate_study(s, storage_url=storage)
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", study)
    path = write_retrain_figure(result, figure or Path("dashboards") / f"retrain-{safe}-{trial}.html")
    if json_out:
        print_json({**result.to_dict(), "figure": str(path)})
        return
    ci = result.ci
    interval = "" if ci is None else f", {round(result.confidence * 100)}% CI [{ci[0]:.3f}, {ci[1]:.3f}]"
    tested = "" if result.study_test is None else f", its policy on the test seeds {result.study_test:.3f}"
    typer.echo(
        f"trial {trial}: retrained {len(result.runs)}× on test seeds: mean {result.mean:.3f}{interval}; "
        f"the study reported {result.study_value:.3f} (tuning seeds){tested}"
    )
    typer.echo(f"wrote {path}")
