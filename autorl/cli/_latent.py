"""``autorl pretrain`` and ``autorl registry list|show|gc|rm``: the latent stage's commands."""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated, Any

import typer

from autorl.cli._app import app, cli_errors, print_json

registry_app = typer.Typer(help="Inspect and clean the CVAE artifact registry.", no_args_is_help=True)
app.add_typer(registry_app, name="registry")

StorageOpt = Annotated[
    str, typer.Option("--storage", help="SQLAlchemy URL of the study database (sqlite:///… or postgresql://…).")
]
ArtifactsOpt = Annotated[str, typer.Option("--artifacts", help="Artifact store: a directory, or s3://bucket.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]


def _hidden_units(text: str) -> tuple[int, ...]:
    from autorl.errors import SpecError

    try:
        units = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise SpecError(f"--hidden-units: must be comma-separated integers such as 256,256, got {text!r}") from None
    return units


def _when(ts: float | None) -> str:
    if ts is None:
        return "-"
    return datetime.fromtimestamp(ts, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S")


@app.command()
@cli_errors
def pretrain(
    dataset: Annotated[Path, typer.Option(help="Dataset HDF5 written by `autorl collect` (or a distilled subset).")],
    storage: StorageOpt,
    artifacts: ArtifactsOpt,
    delta: Annotated[float, typer.Option(help="Plateau threshold δ on the relative improvement.")] = 0.06,
    window: Annotated[int, typer.Option(help="Window W in updates; checks at 2W, 3W, …")] = 10_000,
    patience: Annotated[int, typer.Option(help="Patience P: consecutive plateau checks that stop.")] = 2,
    max_steps: Annotated[int | None, typer.Option(help="Hard cap of an adaptive run (default 1,000,000).")] = None,
    fixed_steps: Annotated[
        int | None, typer.Option(help="Train exactly N updates instead (excludes --max-steps).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of initialisation, noise and batches.")] = 0,
    learning_rate: Annotated[float, typer.Option(help="Imitator learning rate.")] = 1e-4,
    optimizer: Annotated[str, typer.Option(help="adam | adam_w | sgd | rmsprop.")] = "adam",
    batch_size: Annotated[int, typer.Option(help="Transitions per update.")] = 100,
    beta: Annotated[float, typer.Option(help="KL weight β.")] = 0.5,
    hidden_units: Annotated[str, typer.Option(help="Encoder/decoder hidden layers, comma-separated.")] = "256,256",
    activation: Annotated[str, typer.Option(help="Hidden-layer activation.")] = "relu",
    device: Annotated[str, typer.Option(help="Torch device (bit-reproducible on cpu only).")] = "cpu",
    consumer: Annotated[
        str | None, typer.Option(help="Record this use (keeps the artifact from `registry gc`).")
    ] = None,
    source_key: Annotated[
        str | None, typer.Option(help="Identify the data by this key (a distilled-subset key) in the CVAE key.")
    ] = None,
    wait_timeout: Annotated[
        float | None, typer.Option(help="Seconds to wait for another worker's build (default 24 h).")
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Progress bar on stderr.")] = True,
    json_out: JsonOpt = False,
) -> None:
    """Pre-train a CVAE (Algorithm 2, stage 1), or reuse the one the registry already has.

    Many processes may run this at once on one key: exactly one trains, the others wait and
    load. Example: autorl pretrain --dataset reach.h5 --delta 0.06 --window 10000 --patience 2
    --storage sqlite:///studies/reach.db --artifacts studies/artifacts --json
    """
    from autorl.cli._data import refuse_overwrite, sqlite_path
    from autorl.data import load_dataset
    from autorl.latent import CVAEConfig, CVAERegistry

    refuse_overwrite({"--storage": sqlite_path(storage), "--artifacts": Path(artifacts)}, {"--dataset": dataset})
    config = CVAEConfig(
        learning_rate=learning_rate,
        optimizer=optimizer,
        beta=beta,
        batch_size=batch_size,
        hidden_units=_hidden_units(hidden_units),
        activation=activation,
        delta=delta,
        window=window,
        patience=patience,
        max_steps=max_steps,
        fixed_steps=fixed_steps,
        seed=seed,
        device=device,
    )
    ds = load_dataset(dataset)
    with CVAERegistry(storage, artifacts) as registry:
        result = registry.get_or_train(
            config, ds, consumer=consumer, source_key=source_key, progress=progress, wait_timeout=wait_timeout
        )
    if json_out:
        print_json(result.to_dict())
        return
    verb = "reused" if result.reused else "trained"
    typer.echo(
        f"{verb} cvae {result.key}: {result.steps} steps ({result.stop_reason}), {result.seconds:.1f}s of training, "
        f"final recon loss {result.final_recon_loss:.6g}"
    )


def _entry_table(rows: list[Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table()
    table.add_column("key", no_wrap=True, min_width=12)
    for col in ("status", "gen", "task", "steps", "stop", "seconds", "recon", "uses", "saved s", "ready (UTC)"):
        table.add_column(col)
    for e in rows:
        steps = e.steps if e.status == "ready" else f"{e.progress_steps}/{e.step_limit or '?'}"
        table.add_row(
            e.key[:12],
            e.status if e.status != "failed" else f"failed×{e.failures}",
            str(e.generation),
            e.task or "-",
            str(steps),
            e.stop_reason or "-",
            "-" if e.seconds is None else f"{e.seconds:.1f}",
            "-" if e.final_recon_loss is None else f"{e.final_recon_loss:.4g}",
            f"{len(e.uses)} ({e.reuses} reused)",
            f"{e.seconds_saved:.1f}",
            _when(e.ready_at),
        )
    Console().print(table)


@registry_app.command("list")
@cli_errors
def registry_list(
    storage: StorageOpt,
    status: Annotated[str | None, typer.Option(help="Only rows with this status: training | ready | failed.")] = None,
    json_out: JsonOpt = False,
) -> None:
    """List every CVAE in the registry (newest first)."""
    from autorl.latent import CVAERegistry

    with CVAERegistry(storage, None) as registry:
        rows = registry.list(status=status)
    if json_out:
        print_json([e.to_dict() for e in rows])
    else:
        _entry_table(rows)


@registry_app.command("show")
@cli_errors
def registry_show(
    key: Annotated[str, typer.Argument(help="The CVAE key (64 hex characters).")],
    storage: StorageOpt,
    json_out: JsonOpt = False,
) -> None:
    """Show one CVAE: key document, training summary, plateau checks count, uses."""
    from autorl.latent import CVAERegistry

    with CVAERegistry(storage, None) as registry:
        entry = registry.show(key)
    data = entry.to_dict(detail=True)
    if json_out:
        print_json(data)
        return
    from rich.console import Console
    from rich.pretty import Pretty

    Console().print(Pretty(data))


@registry_app.command("gc")
@cli_errors
def registry_gc(
    storage: StorageOpt,
    artifacts: ArtifactsOpt,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Report what would be removed; remove nothing.")] = False,
    min_age: Annotated[
        float,
        typer.Option(
            help="Keep artifacts published or used, and builds alive, within this many seconds "
            "(at least the lease: 60 s, or AUTORL_CVAE_LEASE_SECONDS)."
        ),
    ] = 3600.0,
    json_out: JsonOpt = False,
) -> None:
    """Remove failed rows, abandoned builds, artifacts no trial references, stray payloads.

    Never removes a build with a live lease, an artifact loaded within --min-age, or a payload
    that is not an artifact of the registry study.
    """
    from autorl.errors import RegistryError
    from autorl.latent import CVAERegistry

    with CVAERegistry(storage, artifacts) as registry:
        if not min_age >= registry.lease_seconds:  # also refuses nan
            raise RegistryError(
                f"--min-age: must be at least the lease ({registry.lease_seconds:g} s; AUTORL_CVAE_LEASE_SECONDS), "
                f"got {min_age:g}"
            )
        report = registry.gc(dry_run=dry_run, min_age_seconds=min_age)
    if json_out:
        print_json(report.to_dict())
        return
    verb = "would remove" if dry_run else "removed"
    d = report.to_dict()
    typer.echo(
        f"{verb}: {len(d['failed'])} failed, {len(d['abandoned'])} abandoned, "
        f"{len(d['unreferenced'])} unreferenced, {len(d['orphan_payloads'])} stray payload(s)"
    )


@registry_app.command("rm")
@cli_errors
def registry_rm(
    key: Annotated[str, typer.Argument(help="The CVAE key (64 hex characters).")],
    storage: StorageOpt,
    artifacts: ArtifactsOpt,
) -> None:
    """Drop one CVAE (row, uses and payload); the next request trains it again."""
    from autorl.errors import RegistryError
    from autorl.latent import CVAERegistry

    with CVAERegistry(storage, artifacts) as registry:
        if not registry.delete(key):
            raise RegistryError(f"no CVAE with key {key} (or it changed while removing; retry)")
    typer.echo(f"removed cvae {key}")
