"""``autorl reproduce``: the paper's five configurations, the results table and Figures 2–5.

The command composes the reproduction stage's driver (:func:`autorl.reproduce.reproduce`, which
runs the grid and writes ``results.json``) with the report stage's tables and figures
(:func:`autorl.report.write_results_tables`, :func:`autorl.report.write_paper_figures`).
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated, Any

import typer

from autorl.cli._app import app, cli_errors, fail, print_json
from autorl.cli._data import refuse_overwrite


def _command(
    spec: Path, scale: str, train_seeds: int, workers: int, out: Path | None, window_scale: str | None = None
) -> str:
    parts = ["autorl", "reproduce", str(spec), "--scale", scale, "--train-seeds", str(train_seeds)]
    parts += ["--workers", str(workers)]
    if window_scale is not None:
        parts += ["--window-scale", window_scale]
    if out is not None:
        parts += ["--out", str(out)]
    return shlex.join(parts)


@app.command()
@cli_errors
def reproduce(
    spec: Annotated[Path, typer.Argument(help="Reproduction spec, e.g. studies/reproduce-reach.yaml.")],
    scale: Annotated[
        str, typer.Option(help="Budget: smoke (CI minutes), cpu (a laptop) or paper (1M steps).")
    ] = "smoke",
    train_seeds: Annotated[int, typer.Option(help="Independent policies and CVAEs per configuration.")] = 1,
    workers: Annotated[int, typer.Option(help="Processes running (configuration, seed) jobs in parallel.")] = 1,
    out: Annotated[Path | None, typer.Option(help="Results root overriding the spec's output.")] = None,
    window_scale: Annotated[
        str | None,
        typer.Option(
            help="Override the scale's W rule: a factor in (0, 1] or 'proportional' (W·T/1M, the paper's W/T); "
            "the results directory gets -<rule> appended."
        ),
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print results.json (plus figure paths) on stdout.")] = False,
) -> None:
    """Run the five configurations of Section 4.3 (resuming finished runs), then write the table and figures.

    Writes results.{json,csv,md}, runs/*.json and Figures 2–5 (HTML; PNG when kaleido is
    installed) into <output>/<results>/ (the spec's results name, by default <task>-<scale>).

    Example: autorl reproduce studies/reproduce-reach.yaml --scale cpu --train-seeds 3 --workers 2
    """
    from autorl.report import write_paper_figures, write_results_tables
    from autorl.reproduce import parse_window_scale
    from autorl.reproduce import reproduce as run_reproduction

    rule = None if window_scale is None else parse_window_scale(window_scale)
    if scale not in ("smoke", "cpu", "paper"):
        raise fail(f"--scale: must be smoke, cpu or paper, got {scale!r}")
    if out is not None:
        if out.exists() and not out.is_dir():
            raise fail(f"--out {out}: is a file; give the results root directory")
        refuse_overwrite({"--out": out}, {"SPEC": spec})
    log = None if json_out else (lambda m: typer.echo(m, err=True))
    result = run_reproduction(
        spec,
        scale=scale,
        train_seeds=train_seeds,
        workers=workers,
        out_root=out,
        log=log,
        progress=not json_out,
        command=_command(spec, scale, train_seeds, workers, out, window_scale),
        window_scale=rule,
    )
    write_results_tables(result)
    figures = write_paper_figures(result)
    doc: dict[str, Any] = result.to_dict()
    if json_out:
        print_json({**doc, "out_dir": str(result.out_dir), "figures": {k: str(v) for k, v in figures.items()}})
    else:
        typer.echo((result.out_dir / "results.md").read_text())
        typer.echo(f"table and figures: {result.out_dir}  (open {figures['figures']})")
    if result.failed_runs:
        result.raise_for_failures()
