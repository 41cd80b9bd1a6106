"""The ``autorl`` command line: thin Typer commands over the library, one module per stage.

This package imports every stage and is imported by nothing (DESIGN.md §1).
"""

from __future__ import annotations

from autorl.cli import (
    _data,  # noqa: F401  (registers commands)
    _distill,  # noqa: F401  (registers commands)
    _latent,  # noqa: F401  (registers commands)
    _policy,  # noqa: F401  (registers commands)
    _reproduce,  # noqa: F401  (registers commands)
    _study,  # noqa: F401  (registers commands)
)
from autorl.cli._app import app

__all__ = ["app", "main"]


def main() -> None:
    """Entry point of the ``autorl`` console script."""
    app()
