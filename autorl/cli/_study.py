"""``autorl optimize | worker | compute | dashboard | report``: the study stage's commands."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from autorl.cli._app import app, cli_errors, fail, print_json

_Seeds = Annotated[
    int | None,
    typer.Option(
        help="Training seeds per trial, trained as members of one batch (budget.seeds_per_trial; --batch a multiple)."
    ),
]
_PROXY_HELP = "HOST:PORT of an `autorl storage-proxy` serving --storage: Optuna's calls go through it (storage.proxy)."

# the compute options `optimize` and `worker` share (each overrides the spec's budget field)
_Batch = Annotated[int | None, typer.Option(help="Trials each worker trains at once (budget.batch; 1: one at a time).")]
_Device = Annotated[str | None, typer.Option(help="Torch device of batched training, e.g. cuda.")]
_Precision = Annotated[
    str | None, typer.Option(help="auto, fp32 or bf16 arithmetic of batched training (budget.precision).")
]
_Threads = Annotated[
    str | None,
    typer.Option(
        help="Torch threads of each worker's training, or auto: the usable cores shared out (budget.threads)."
    ),
]
_Reproducible = Annotated[
    bool | None,
    typer.Option(
        "--reproducible/--no-reproducible",
        help="One worker on fixed threads (1 unless --threads): identical trials run after run (budget.reproducible).",
    ),
]


def _with_proxy(spec: Any, proxy: str | None) -> Any:
    """``spec`` with ``storage.proxy`` set from ``--storage-proxy`` (validated as the spec field is)."""
    if proxy is None:
        return spec
    from autorl._optuna_compat import parse_proxy_address

    parse_proxy_address(proxy)
    return spec.model_copy(update={"storage": spec.storage.model_copy(update={"proxy": proxy})})


@app.command("storage-proxy")
@cli_errors
def storage_proxy(
    storage: Annotated[str, typer.Option(help="The database to serve, e.g. postgresql://user@host/db.")],
    host: Annotated[str, typer.Option(help="Address to listen on.")] = "0.0.0.0",
    port: Annotated[int, typer.Option(help="Port to listen on.")] = 13000,
    threads: Annotated[int, typer.Option(help="gRPC threads serving the workers' calls.")] = 16,
    connections: Annotated[int, typer.Option(help="Database connections this proxy holds at most (its pool).")] = 4,
) -> None:
    """Serve a study database to many workers over gRPC (Optuna's storage proxy).

    Workers then take --storage-proxy HOST:PORT beside --storage URL: their Optuna calls go
    through the proxy, and each opens at most storage.connections short-lived connections of its
    own (CVAE registry, ledger, heartbeats). Needs `pip install 'autorl[grpc]'`.

    Example: autorl storage-proxy --storage postgresql://autorl@db/autorl --port 13000
    """
    from autorl._db import set_connections
    from autorl._optuna_compat import serve_storage_proxy

    if not 0 < port < 65536:
        raise fail(f"--port {port}: expected 1–65535")
    if threads < 1:
        raise fail(f"--threads {threads}: expected ≥ 1")
    if connections < 1:
        raise fail(f"--connections {connections}: expected ≥ 1")
    set_connections(connections)
    try:
        serve_storage_proxy(storage, host=host, port=port, threads=threads, on_ready=lambda m: typer.echo(m))
    except KeyboardInterrupt:
        typer.echo("storage proxy stopped")


def _print_summary(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    c = summary["compute"]
    table = Table(title=f"study {summary['study_name']}", show_header=False)
    table.add_row(
        "trials complete / pruned / failed", f"{summary['n_complete']} / {summary['n_pruned']} / {summary['n_failed']}"
    )
    data = summary.get("data") or {}
    if data.get("objective") == "fqe":
        where = "no simulator" if not data.get("simulator", True) else "env evaluated beside it"
        table.add_row("objective", f"FQE estimate on held-out episodes ({where})")
    if data.get("success_term") is False:
        table.add_row("distillation success term", "off (the task has no goal)")
    table.add_row("best value", "-" if summary["best_value"] is None else f"{summary['best_value']:.4f}")
    table.add_row(
        "best params",
        ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in summary["best_params"].items()),
    )
    seeds = summary.get("best_seeds")
    if seeds:
        values = ", ".join("failed" if v is None else f"{v:.4f}" for v in seeds["seed_values"] or [])
        ci = seeds.get("seed_value_ci95")
        table.add_row(
            f"best trial's {len(seeds['seed_values'] or [])} seeds ({seeds['seed_aggregate']})",
            values + ("" if not ci else f"; 95% CI of the mean {ci[0]:.4f} … {ci[1]:.4f}"),
        )
    ratio = c["cost_ratio_vs_coupled"]
    table.add_row(
        "seconds: this study vs the same trials as stock PLAS",
        f"{c['actual_seconds']:.1f} vs {c['coupled_equivalent_seconds']:.1f}"
        + ("" if ratio is None else f" (cost ratio {ratio:.3f})"),
    )
    table.add_row(
        "CVAE trainings / reuses", f"{c['cvae_trainings']} / {c['cvae_reuses']} ({c['distinct_cvae_keys']} keys)"
    )
    table.add_row(
        "CVAE seconds trained / not retrained (reused)",
        f"{c['cvae_seconds_trained']:.1f} / {c['cvae_seconds_saved']:.1f}",
    )
    tests = summary.get("tests") or {}
    show_success = data.get("success_term", True)  # Hopper has no success to report
    for row in tests.get("trials", []):
        success = f"success {row['test_success_rate']:.2f}" if show_success else ""
        if data.get("objective") == "fqe":  # an estimate and a return: no gap to speak of
            table.add_row(
                f"trial {row['trial']}: FQE estimate / held-out test",
                f"{row['tuning_value']:.4f} / {row['test_reward_mean']:.4f}" + (f" ({success})" if success else ""),
            )
            continue
        table.add_row(
            f"trial {row['trial']}: tuning / held-out test",
            f"{row['tuning_value']:.4f} / {row['test_reward_mean']:.4f} (gap {row['gap']:+.4f}"
            + (f", {success})" if success else ")"),
        )
    chosen = next((r for r in tests.get("trials", []) if r["trial"] == tests.get("best_on_tuning")), None)
    if chosen is not None:  # what tuning picked, scored on test seeds (never a pick by test score)
        table.add_row(f"test score of the tuning-chosen trial {chosen['trial']}", f"{chosen['test_reward_mean']:.4f}")
    Console().print(table)


def _threads(value: str | None) -> int | str | None:
    """``--threads``: ``auto`` or an integer (validated by the spec: 1 … 1024)."""
    if value is None or value == "auto":
        return value
    try:
        return int(value)
    except ValueError:
        raise fail(f"--threads {value}: expected an integer ≥ 1 or auto") from None


@app.command()
@cli_errors
def optimize(
    spec: Annotated[Path, typer.Argument(help="YAML study spec, e.g. studies/quickstart.yaml.")],
    n_trials: Annotated[
        int | None, typer.Option(help="Total COMPLETE+PRUNED trials, ≥ 1 (default: the spec's).")
    ] = None,
    workers: Annotated[int, typer.Option(help="Local worker processes sharing the storage (1–64).")] = 1,
    batch: _Batch = None,
    device: _Device = None,
    precision: _Precision = None,
    threads: _Threads = None,
    reproducible: _Reproducible = None,
    seeds_per_trial: _Seeds = None,
    storage: Annotated[str | None, typer.Option(help="SQLAlchemy URL overriding the spec's.")] = None,
    storage_proxy: Annotated[str | None, typer.Option(help=_PROXY_HELP)] = None,
    study_name: Annotated[str | None, typer.Option(help="Study name overriding the spec's.")] = None,
    allow_spec_change: Annotated[
        bool,
        typer.Option(
            "--allow-spec-change",
            help="Resume a study created with another spec or dataset (the change is recorded in the study).",
        ),
    ] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Run (or resume) a study: each latent space trained once, reused by many pruned trials.

    Resuming with a spec or dataset that differs from the one the study was created with is
    refused (with the diff) unless --allow-spec-change.

    Example: autorl optimize studies/quickstart.yaml --workers 2
    """
    from autorl.study import load_spec, run_study, summarize_study

    s = _with_proxy(
        load_spec(spec).with_compute(
            batch=batch,
            precision=precision,
            device=device,
            threads=_threads(threads),
            reproducible=reproducible,
            seeds_per_trial=seeds_per_trial,
        ),
        storage_proxy,
    )
    log = None if json_out else (lambda m: typer.echo(m))
    study = run_study(
        s,
        n_trials=n_trials,
        workers=workers,
        storage=storage,
        study_name=study_name,
        log=log,
        progress=not json_out,
        allow_spec_change=allow_spec_change,
    )
    summary = summarize_study(study, storage or s.storage_url).to_dict()
    if json_out:
        print_json(summary)
    else:
        _print_summary(summary)
        from autorl._redact import redact_url

        shown = redact_url(storage or s.storage_url)
        typer.echo(f"inspect: autorl dashboard --storage {shown} --artifacts {s.artifacts_dir}")
    if summary["no_complete"] is not None:
        _nothing_complete(summary, s.pruner.name)


def _nothing_complete(summary: dict[str, Any], pruner: str) -> None:
    """A study that ran but kept nothing: what to try, then exit 0 (its trials were pruned: the search
    ran as asked) or 1 (every trial failed: the root cause)."""
    if summary["n_complete"] or summary["n_running"]:
        return
    if summary["n_pruned"]:
        typer.echo(
            f"{summary['no_complete']}: nothing to test, export or retrain. To try: a gentler pruner "
            f"(e.g. {pruner} with n_warmup_steps, or NopPruner), more budget.policy_steps, or a wider search space"
        )
        return
    raise fail(f"every trial failed ({summary['failure'] or 'no reason recorded'}); fix it and rerun", code=1)


@app.command()
@cli_errors
def worker(
    spec: Annotated[Path, typer.Argument(help="The study's YAML spec (same file as the first machine's).")],
    storage: Annotated[str, typer.Option(help="Shared storage, e.g. postgresql://user@host/db.")],
    storage_proxy: Annotated[str | None, typer.Option(help=_PROXY_HELP)] = None,
    study_name: Annotated[str | None, typer.Option(help="Study name (default: the spec's).")] = None,
    artifacts: Annotated[str | None, typer.Option(help="Shared artifact root (default: the spec's).")] = None,
    n_trials: Annotated[int | None, typer.Option(help="Total trials of the study, ≥ 1.")] = None,
    batch: _Batch = None,
    device: _Device = None,
    precision: _Precision = None,
    threads: _Threads = None,
    reproducible: _Reproducible = None,
    seeds_per_trial: _Seeds = None,
    allow_spec_change: Annotated[
        bool,
        typer.Option(
            "--allow-spec-change",
            help="Join a study created with another spec or dataset (the change is recorded in the study).",
        ),
    ] = False,
) -> None:
    """Join an existing study from another machine and run trials until the study is done.

    The spec and dataset must be the ones the study was created with (else refused, with the
    diff, unless --allow-spec-change); the worker's sampler seed is made unique in the study.

    Example: autorl worker studies/reach-cpu.yaml --storage postgresql://autorl@db/autorl --artifacts /shared/autorl
    """
    from autorl.study import join_study, load_spec

    s = _with_proxy(
        load_spec(spec).with_compute(
            batch=batch,
            precision=precision,
            device=device,
            threads=_threads(threads),
            reproducible=reproducible,
            seeds_per_trial=seeds_per_trial,
        ),
        storage_proxy,
    )
    if artifacts is not None:
        s = s.model_copy(update={"storage": s.storage.model_copy(update={"artifacts": artifacts})})
    join_study(s, storage=storage, study_name=study_name, n_trials=n_trials, allow_spec_change=allow_spec_change)


@app.command()
@cli_errors
def compute(
    study: Annotated[str, typer.Argument(help="Study name.")],
    storage: Annotated[
        str, typer.Option(help="SQLAlchemy URL of the study database.")
    ] = "sqlite:///studies/quickstart.db",
    json_out: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
) -> None:
    """Per-trial and total compute: CVAE trained vs reused, seconds saved, ratio vs coupled PLAS.

    Example: autorl compute quickstart --storage sqlite:///studies/quickstart.db --json
    """
    from rich.console import Console
    from rich.table import Table

    from autorl._redact import redact_url
    from autorl.errors import AutorlError
    from autorl.study import compute_report

    report = compute_report(storage, study)
    if not report.trials:
        raise AutorlError(f"no ledger rows for study {study!r} in {redact_url(storage)}")
    if json_out:
        import optuna

        from autorl._optuna_compat import open_optuna_storage
        from autorl.study import summarize_tests

        loaded = optuna.load_study(study_name=study, storage=open_optuna_storage(storage))
        print_json({**report.to_dict(), "tests": summarize_tests(loaded).to_dict()})
        return
    table = Table(title=f"compute of {study}")
    for col in ("trial", "state", "cvae key", "reused", "cvae s", "saved s", "policy s", "eval s"):
        table.add_column(col)
    for r in report.trials:
        table.add_row(
            str(r.trial_number),
            r.state,
            r.cvae_key[:10],
            str(r.cvae_reused),
            f"{r.cvae_seconds:.1f}",
            f"{r.cvae_seconds_saved:.1f}",
            f"{r.policy_seconds:.1f}",
            f"{r.eval_seconds:.1f}",
        )
    Console().print(table)
    for k, v in report.totals.items():
        typer.echo(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")


@app.command()
@cli_errors
def dashboard(
    storage: Annotated[
        str, typer.Option(help="SQLAlchemy URL of the study database.")
    ] = "sqlite:///studies/quickstart.db",
    artifacts: Annotated[Path, typer.Option(help="Artifact store root (CVAE artifacts).")] = Path("studies/artifacts"),
    host: Annotated[str, typer.Option(help="Interface to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port.")] = 8080,
) -> None:
    """Start optuna-dashboard on the study database with the artifact store attached.

    Example: autorl dashboard --storage sqlite:///studies/quickstart.db --artifacts studies/artifacts
    """
    from autorl.report import serve_dashboard

    typer.echo(f"optuna-dashboard on http://{host}:{port}/ (Ctrl-C to stop)")
    serve_dashboard(storage=storage, artifacts=artifacts, host=host, port=port)


@app.command()
@cli_errors
def report(
    study: Annotated[str, typer.Argument(help="Study name.")],
    out: Annotated[Path, typer.Option(help="HTML file to write, e.g. dashboards/quickstart.html.")],
    storage: Annotated[
        str, typer.Option(help="SQLAlchemy URL of the study database.")
    ] = "sqlite:///studies/quickstart.db",
    artifacts: Annotated[Path, typer.Option(help="Artifact store root (for CVAE loss curves).")] = Path(
        "studies/artifacts"
    ),
) -> None:
    """Write a plotly report: history, importances, compute saved, the study's CVAE loss curves.

    Example: autorl report quickstart --out dashboards/quickstart.html
    """
    from autorl.cli._data import refuse_overwrite, sqlite_path
    from autorl.report import write_study_report

    refuse_overwrite({"--out": out}, {"--storage": sqlite_path(storage), "--artifacts": artifacts})
    path = write_study_report(study_name=study, storage=storage, artifacts=artifacts, out=out)
    typer.echo(f"wrote {path}")
