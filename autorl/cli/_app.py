"""The Typer application object and the helpers every command module shares.

Commands only parse, call one library function and print. Library errors are typed
(:class:`autorl.errors.AutorlError`); :func:`cli_errors` turns them into one line on stderr
and exit code 2, never a traceback for a user mistake. Every error line and every ``--json``
document passes through :func:`autorl._redact.redact_text` on the way out, so a storage
password (``postgresql://user:password@…``) is printed as ``***`` whichever message carried it.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer

from autorl._redact import redact_text
from autorl.errors import AutorlError

__all__ = ["app", "cli_errors", "fail", "print_json"]

app = typer.Typer(
    name="autorl",
    help="AutoRL for offline RL in a latent action space: PLAS with a decoupled, adaptive CVAE.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

F = TypeVar("F", bound=Callable[..., Any])


@app.callback()
def _options(
    verbose: bool = typer.Option(False, "--verbose", help="Show Optuna's INFO lines (study created, trial finished)."),
) -> None:
    """AutoRL for offline RL in a latent action space: PLAS with a decoupled, adaptive CVAE."""
    import logging

    import optuna

    # our own progress lines say what a study does; Optuna's INFO lines repeat it on the first screen
    optuna.logging.set_verbosity(logging.INFO if verbose else logging.WARNING)


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print ``error: message`` on stderr (passwords in URLs masked) and return the Exit to raise."""
    typer.echo(f"error: {redact_text(message)}", err=True)
    return typer.Exit(code)


def cli_errors(fn: F) -> F:
    """Turn :class:`AutorlError` (and Ctrl-C) into a one-line message and a non-zero exit."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except AutorlError as exc:
            raise fail(str(exc)) from None
        except KeyboardInterrupt:
            typer.echo("interrupted; completed work is kept and a rerun resumes", err=True)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def print_json(obj: Any) -> None:
    """Print ``obj`` as JSON on stdout (one document, for ``--json`` flags; URL passwords masked)."""
    sys.stdout.write(redact_text(json.dumps(obj, indent=2, default=str)) + "\n")
    sys.stdout.flush()
