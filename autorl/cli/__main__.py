"""``python -m autorl.cli``: the same as the ``autorl`` console script."""

from __future__ import annotations

from autorl.cli import main

main()
