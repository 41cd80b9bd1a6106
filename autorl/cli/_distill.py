"""``autorl distill`` and ``autorl distill k-sweep``: the distill stage's commands.

``autorl distill DATASET …`` is short for ``autorl distill run DATASET …``: the group runs its
default command whenever the first argument is not a subcommand name.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

from autorl.cli._app import app, cli_errors, print_json
from autorl.cli._data import refuse_overwrite

__all__ = ["distill_app"]

_DEFAULT_COMMAND = "run"


class _DefaultCommandGroup(TyperGroup):
    """A group that treats ``distill ARGS`` as ``distill run ARGS`` unless ARGS[0] is a subcommand."""

    # ctx is typer's vendored click Context (typer._click); Any keeps the override compatible
    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            args = [_DEFAULT_COMMAND, *args]
        return super().parse_args(ctx, args)


distill_app = typer.Typer(
    cls=_DefaultCommandGroup,
    help=(
        "Distil a dataset to its top-α episodes (Algorithm 1), or compare cluster counts K (Appendix C). "
        "`autorl distill DATASET ...` is short for `autorl distill run DATASET ...`."
    ),
    no_args_is_help=True,
)
app.add_typer(distill_app, name="distill")


def _cache_dir(cache_dir: Path | None, no_cache: bool) -> Path | None:
    if no_cache:
        return None
    if cache_dir is not None:
        return cache_dir
    return Path(os.environ.get("AUTORL_HOME", "~/.autorl")).expanduser() / "cache" / "distill"


def _parse_ks(text: str) -> tuple[int, ...]:
    from autorl.errors import DistillError

    try:
        return tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise DistillError(f"--ks: must be comma-separated integers, e.g. 500,1000,2000, got {text!r}") from None


DatasetArg = Annotated[Path, typer.Argument(help="Input dataset HDF5 file (written by `autorl collect`).")]
AlphaOpt = Annotated[float, typer.Option("--alpha", help="Retention rate α in (0, 1]: keep ⌊α·|unique|⌋ episodes.")]
WTqOpt = Annotated[float, typer.Option("--w-tq", help="Weight of normalised TQ in the score (≥ 0).")]
WSacoOpt = Annotated[float, typer.Option("--w-saco", help="Weight of normalised SACo in the score (≥ 0).")]
TauOpt = Annotated[float, typer.Option("--tau", help="Success threshold on ‖achieved − desired goal‖ (> 0).")]
MinLenOpt = Annotated[int, typer.Option("--min-length", help="Drop episodes with fewer transitions (≥ 1).")]
GammaOpt = Annotated[float, typer.Option("--gamma", help="Discount of TQ in (0, 1]; the paper uses 1.")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Seed of MiniBatchKMeans.")]
ChunkOpt = Annotated[int, typer.Option("--chunk-size", help="State-action pairs per partial_fit/predict chunk.")]
PassesOpt = Annotated[int, typer.Option("--passes", help="partial_fit passes over the pairs.")]
CacheOpt = Annotated[
    Path | None, typer.Option("--cache-dir", help="Result cache (default: $AUTORL_HOME/cache/distill).")
]
NoCacheOpt = Annotated[bool, typer.Option("--no-cache", help="Neither read nor write the cache.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")]
ProgressOpt = Annotated[bool, typer.Option("--progress/--no-progress", help="Progress bars on stderr.")]


def _config(**fields: Any) -> Any:
    from autorl.distill import DistillConfig

    return DistillConfig(**fields)


@distill_app.command(_DEFAULT_COMMAND)
@cli_errors
def distill_run(
    dataset: DatasetArg,
    out: Annotated[Path, typer.Option("--out", help="Output HDF5 path of the distilled subset (atomic).")],
    alpha: AlphaOpt = 0.5,
    k: Annotated[int, typer.Option("--k", help="Number of MiniBatchKMeans clusters.")] = 2000,
    w_tq: WTqOpt = 1.0,
    w_saco: WSacoOpt = 1.0,
    tau: TauOpt = 0.05,
    min_length: MinLenOpt = 2,
    gamma: GammaOpt = 1.0,
    seed: SeedOpt = 0,
    chunk_size: ChunkOpt = 65_536,
    passes: PassesOpt = 1,
    cache_dir: CacheOpt = None,
    no_cache: NoCacheOpt = False,
    json_out: JsonOpt = False,
    progress: ProgressOpt = True,
) -> None:
    """Keep the top-α episodes by TQ, SACo and success (Algorithm 1); writes OUT and OUT's .distill.json.

    Example: autorl distill reach.h5 --alpha 0.5 --k 2000 --w-tq 1 --w-saco 1 --tau 0.05 --out reach-d.h5 --json
    """
    from autorl._fs import atomic_write_text, canonical_json
    from autorl.data import load_dataset, save_dataset
    from autorl.distill import distill_dataset

    report = out.with_name(out.stem + ".distill.json")
    refuse_overwrite({"--out": out, "its report": report}, {"DATASET": dataset})
    config = _config(
        alpha=alpha,
        k=k,
        w_tq=w_tq,
        w_saco=w_saco,
        tau=tau,
        min_length=min_length,
        gamma=gamma,
        seed=seed,
        chunk_size=chunk_size,
        n_passes=passes,
    )
    ds = load_dataset(dataset)
    result = distill_dataset(ds, config, cache_dir=_cache_dir(cache_dir, no_cache), progress=progress)
    save_dataset(result.dataset, out)
    summary = result.to_dict() | {"input": str(dataset), "out": str(out)}
    atomic_write_text(report, canonical_json(summary))
    summary["report"] = str(report)
    if json_out:
        print_json(summary)
        return
    typer.echo(
        f"kept {result.n_selected} of {result.n_unique} unique episodes "
        f"({result.n_input} in, {result.n_short} short, {result.n_duplicate} duplicate; "
        f"{int(result.success[result.selected_episode_indices].sum())} kept succeed); "
        f"{result.dataset.n_transitions} transitions -> {out}"
    )
    typer.echo(f"key {result.cache_key}{' (from cache)' if result.from_cache else ''}; details in {report}")


@distill_app.command("k-sweep")
@cli_errors
def distill_k_sweep(
    dataset: DatasetArg,
    out: Annotated[Path, typer.Option("--out", help="Output directory for k_sweep.json and k_sweep.html.")],
    ks: Annotated[str, typer.Option("--ks", help="Comma-separated cluster counts.")] = "500,1000,2000,4000,5000",
    alpha: AlphaOpt = 0.5,
    w_tq: WTqOpt = 1.0,
    w_saco: WSacoOpt = 1.0,
    tau: TauOpt = 0.05,
    min_length: MinLenOpt = 2,
    gamma: GammaOpt = 1.0,
    seed: SeedOpt = 0,
    chunk_size: ChunkOpt = 65_536,
    passes: PassesOpt = 1,
    n_neighbors: Annotated[int, typer.Option("--knn", help="k of the k-NN spread (Eq. 10).")] = 50,
    grid_size: Annotated[int, typer.Option("--grid-size", help="Bins per axis of the PCA-2D grid (Eq. 11).")] = 50,
    max_points: Annotated[
        int, typer.Option("--max-points", help="Subsample each subset to at most this many pairs.")
    ] = 20_000,
    cache_dir: CacheOpt = None,
    no_cache: NoCacheOpt = False,
    json_out: JsonOpt = False,
    progress: ProgressOpt = True,
) -> None:
    """Compare K by k-NN spread and PCA-2D bin density of the top-α subsets (Appendix C, Figure 5).

    Example: autorl distill k-sweep reach.h5 --ks 500,1000,2000,4000,5000 --out reports/k-sweep --json
    """
    from autorl._fs import atomic_write_text, canonical_json
    from autorl.data import load_dataset
    from autorl.distill import KSweepConfig, sweep_k
    from autorl.errors import SpecError
    from autorl.report import plot_k_sensitivity

    if out.exists() and not out.is_dir():
        raise SpecError(f"--out {out}: is a file; k-sweep writes k_sweep.json and k_sweep.html into a directory")
    json_path, html_path = out / "k_sweep.json", out / "k_sweep.html"
    refuse_overwrite({"--out": json_path, "its figure": html_path}, {"DATASET": dataset})
    dconfig = _config(
        alpha=alpha,
        k=1,  # replaced by each K
        w_tq=w_tq,
        w_saco=w_saco,
        tau=tau,
        min_length=min_length,
        gamma=gamma,
        seed=seed,
        chunk_size=chunk_size,
        n_passes=passes,
    )
    config = KSweepConfig(
        ks=_parse_ks(ks),
        distill=dconfig,
        n_neighbors=n_neighbors,
        grid_size=grid_size,
        max_points=max_points,
        seed=seed,
    )
    ds = load_dataset(dataset)
    result = sweep_k(ds, config, cache_dir=_cache_dir(cache_dir, no_cache), progress=progress)
    out.mkdir(parents=True, exist_ok=True)
    payload = result.to_dict() | {"input": str(dataset)}
    atomic_write_text(json_path, canonical_json(payload))
    atomic_write_text(html_path, plot_k_sensitivity(result).to_html(include_plotlyjs=True, full_html=True))
    payload |= {"json": str(json_path), "html": str(html_path)}
    if json_out:
        print_json(payload)
        return
    for p in result.points:
        mark = "  Pareto-optimal" if p.pareto else ""
        typer.echo(f"K={p.k:>6}  spread={p.spread:.4f}  density={p.density:.2f}  episodes={p.n_selected}{mark}")
    typer.echo(f"wrote {json_path} and {html_path}")
