"""``autorl collect`` and ``autorl dataset info``: the data stage's commands.

Also :func:`refuse_overwrite`, the one check every command with an output path runs first:
an output that would replace one of the command's inputs is refused before any work.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from autorl.cli._app import app, cli_errors, print_json

if TYPE_CHECKING:
    from autorl.data import DDPGHERConfig

__all__ = ["dataset_app", "refuse_overwrite", "sqlite_path"]


def sqlite_path(url: str | None) -> Path | None:
    """The database file of a ``sqlite:///…`` URL (None for another backend, or no URL)."""
    if not url:
        return None
    from autorl._db import sqlite_file

    return sqlite_file(url)


def _same(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        try:
            return os.path.samefile(a, b)
        except OSError:
            pass
    return a.expanduser().resolve() == b.expanduser().resolve()


def refuse_overwrite(outputs: Mapping[str, Path | None], inputs: Mapping[str, Path | None]) -> None:
    """Refuse, before any work, an output path that is one of the inputs (by any spelling or link).

    Args:
        outputs: option name → a path the command writes (None: not given).
        inputs: option name → a path the command reads (None: not given).

    Raises:
        SpecError: ``--out reach.h5: would overwrite the input DATASET reach.h5; choose another path``.
    """
    from autorl.errors import SpecError

    for out_name, out in outputs.items():
        if out is None:
            continue
        for in_name, src in inputs.items():
            if src is not None and _same(Path(out), Path(src)):
                raise SpecError(f"{out_name} {out}: would overwrite the input {in_name} {src}; choose another path")


dataset_app = typer.Typer(help="Inspect offline datasets.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")


def _print_summary(summary: dict[str, object]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(show_header=False, box=None)
    for k, v in summary.items():
        table.add_row(f"[bold]{k}[/bold]", f"{v:.4f}" if isinstance(v, float) else str(v))
    Console().print(table)


@app.command()
@cli_errors
def collect(
    task: Annotated[str, typer.Option(help="Task short name (FetchReachDense) or Gymnasium id.")],
    out: Annotated[Path, typer.Option(help="Output HDF5 path (written atomically).")],
    behaviour: Annotated[
        str, typer.Option(help="Behaviour family: scripted | ddpg-her (Fetch) | sac (other Gymnasium tasks).")
    ] = "scripted",
    episodes: Annotated[int, typer.Option(help="Number of episodes (50% expert, 50% medium-expert).")] = 200,
    seed: Annotated[int, typer.Option(help="Seed; the dataset is a pure function of it.")] = 0,
    workers: Annotated[int | None, typer.Option(help="Rollout processes (default: all cores).")] = None,
    models_dir: Annotated[
        Path | None, typer.Option(help="ddpg-her/sac: where agents are trained/checkpointed (resumable).")
    ] = None,
    timesteps: Annotated[
        int | None, typer.Option(help="ddpg-her: cap on training timesteps; sac: total timesteps (default 100k).")
    ] = None,
    ddpg_her: Annotated[
        list[str] | None,
        typer.Option(
            "--ddpg-her",
            metavar="KEY=VALUE",
            help="ddpg-her: one training setting (repeatable; the fields of a spec's collect.ddpg_her), "
            "e.g. --ddpg-her tau=0.002 --ddpg-her net_arch=[256,256,256].",
        ),
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the dataset summary as JSON.")] = False,
) -> None:
    """Collect an offline dataset (50/50 expert/medium-expert) and save it as HDF5.

    ddpg-her and sac train their agents in --models-dir first (resumable; a fresh directory
    trains from scratch, a finished one is reused).

    Example: autorl collect --task FetchReachDense --behaviour scripted --episodes 200 --out reach.h5
    """
    from autorl.data import collect_to_file, summarize_dataset
    from autorl.errors import SpecError

    if out.is_dir():
        raise SpecError(f"--out {out}: is a directory; give the HDF5 file to write, e.g. {out / 'data.h5'}")
    if ddpg_her and behaviour != "ddpg-her":
        raise SpecError(f"--ddpg-her: sets DDPG+HER training, which --behaviour {behaviour} does not use")
    config = _ddpg_her_settings(ddpg_her or [])
    refuse_overwrite({"--out": out}, {"--models-dir": models_dir})
    ds = collect_to_file(
        out,
        task=task,
        behaviour=behaviour,
        n_episodes=episodes,
        seed=seed,
        workers=workers,
        timesteps=timesteps,
        agents_dir=models_dir,
        ddpg_her=config,
        progress=not json_out,
    )
    summary = summarize_dataset(ds, path=str(out)).to_dict()
    if json_out:
        print_json(summary)
    else:
        _print_summary(summary)


def _ddpg_her_settings(items: list[str]) -> DDPGHERConfig | None:
    """``--ddpg-her KEY=VALUE`` items as a validated config (values are YAML: 0.002, true, [256, 256])."""
    import yaml

    from autorl.data import DDPGHERConfig
    from autorl.errors import ConfigError, SpecError

    if not items:
        return None
    data: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SpecError(f"--ddpg-her {item!r}: must be KEY=VALUE, e.g. --ddpg-her tau=0.002")
        try:
            data[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise SpecError(
                f"--ddpg-her {key.strip()}: {value!r} is not a YAML value (a number, true/false, [a, b])"
            ) from None
    try:
        return DDPGHERConfig.from_dict(data)
    except ConfigError as exc:
        raise SpecError(exc.at(f"--ddpg-her {exc.field}")) from None
    except (TypeError, ValueError) as exc:
        raise SpecError(f"--ddpg-her: {exc}") from None


@app.command("trim-agents")
@cli_errors
def trim_agents(
    run_dir: Annotated[Path, typer.Argument(help="A ddpg-her agents directory whose training found its expert.")],
    out: Annotated[Path, typer.Argument(help="A new or empty directory for the trimmed copy.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the copy's result as JSON.")] = False,
) -> None:
    """Copy the expert and medium-expert of a finished ddpg-her run, small enough to commit.

    A collection (`autorl collect --models-dir OUT`, a spec's dataset.collect.agents) reuses the
    copy and trains nothing; the copy cannot be resumed to train further.

    Example: autorl trim-agents studies/data/quickstart-reach-ddpg-agents studies/agents/FetchReachDense-ddpg
    """
    from autorl.data import trim_agents as trim

    result = trim(run_dir, out)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    if json_out:
        print_json({**result.to_dict(), "bytes": size})
    else:
        _print_summary(
            {
                "out": str(out),
                "expert": f"{result.expert_timesteps} timesteps, success {result.expert_success:.2f}",
                "medium-expert": f"{result.medium_timesteps} timesteps, success {result.medium_success:.2f}",
                "size": f"{size / 1e6:.1f} MB",
            }
        )


@dataset_app.command("info")
@cli_errors
def dataset_info(
    path: Annotated[Path, typer.Argument(help="Dataset HDF5 file.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
) -> None:
    """Episodes, transitions, success rate, returns, fingerprint and behaviour mix of a dataset.

    Example: autorl dataset info reach.h5 --json
    """
    from autorl.data import load_dataset, summarize_dataset

    summary = summarize_dataset(load_dataset(path), path=str(path)).to_dict()
    if json_out:
        print_json(summary)
    else:
        _print_summary(summary)


@dataset_app.command("import")
@cli_errors
def dataset_import(
    source: Annotated[
        str, typer.Argument(help="minari:DATASET_ID (local Minari storage) or d3rlpy:PATH (an MDPDataset .h5).")
    ],
    out: Annotated[Path, typer.Option(help="Where the converted dataset is written (atomically) and cached.")],
    task: Annotated[
        str | None, typer.Option(help="Task to evaluate on (default: the Minari dataset's env; required for d3rlpy).")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the dataset summary as JSON.")] = False,
) -> None:
    """Convert a Minari dataset or a d3rlpy file once into autorl's dataset format.

    Nothing is downloaded: Minari ids are read from local storage (MINARI_DATASETS_PATH). A file
    already at --out that came from the same source is reused as is.

    Example: autorl dataset import minari:mujoco/hopper/medium-v0 --out hopper.h5
    """
    from autorl.data import import_to_file, parse_source, summarize_dataset
    from autorl.errors import SpecError

    src = parse_source(source)
    if out.is_dir():
        raise SpecError(f"--out {out}: is a directory; give the HDF5 file to write, e.g. {out / 'data.h5'}")
    refuse_overwrite({"--out": out}, {"SOURCE": Path(src.ref) if src.kind == "d3rlpy" else None})
    ds, converted = import_to_file(src, out, task=task)
    summary = {**summarize_dataset(ds, path=str(out)).to_dict(), "source": str(src), "converted": converted}
    if json_out:
        print_json(summary)
    else:
        _print_summary(summary)
