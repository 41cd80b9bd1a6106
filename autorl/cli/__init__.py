"""The ``autorl`` command line: thin Typer commands over the library, one module per stage.

This package imports every stage and is imported by nothing (DESIGN.md §1). Importing it
first silences two third-party start-up notices (:func:`autorl._quiet.quiet`): here rather
than only in :func:`main` because a spawn/forkserver child of the CLI (study and
reproduction workers, rollout pools) re-imports the console script, and with it this package,
before it runs anything else.
"""

from __future__ import annotations

from autorl._quiet import quiet

quiet()

from autorl.cli import (  # noqa: E402  (after quiet(): nothing below may print a notice first)
    _data,  # noqa: F401  (registers commands)
    _distill,  # noqa: F401  (registers commands)
    _latent,  # noqa: F401  (registers commands)
    _outputs,  # noqa: F401  (registers commands)
    _policy,  # noqa: F401  (registers commands)
    _reproduce,  # noqa: F401  (registers commands)
    _study,  # noqa: F401  (registers commands)
)
from autorl.cli._app import app  # noqa: E402

__all__ = ["app", "main"]


def main() -> None:
    """Entry point of the ``autorl`` console script."""
    quiet()
    app()
