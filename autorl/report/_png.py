"""PNG copies of figures through kaleido, or one line saying why there are none.

Kaleido (``pip install "autorl[report]"``) renders plotly figures in a headless Chrome or
Chromium it finds on the machine (``apt-get install chromium``; ``BROWSER_PATH`` names
another). Where either is missing the HTML stays the figure of record and the caller gets a
one-line notice instead of a traceback.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["png_unavailable", "write_pngs"]

_NO_KALEIDO = (
    'PNG figures skipped: kaleido is not installed (pip install "autorl[report]"; it needs Chrome or Chromium)'
)
_NO_BROWSER = "PNG figures skipped: kaleido found no Chrome or Chromium (apt-get install chromium, or set BROWSER_PATH)"


def png_unavailable() -> str | None:
    """Why no PNG can be written here (None: kaleido is importable; a browser is checked on use)."""
    return None if importlib.util.find_spec("kaleido") is not None else _NO_KALEIDO


def _reason(exc: BaseException) -> str:
    text = str(exc)
    if "chrome" in text.lower() or "chromium" in text.lower() or "browser" in text.lower():
        return _NO_BROWSER
    first = next((line.strip() for line in text.splitlines() if line.strip()), "")
    return f"PNG figures skipped: {type(exc).__name__}: {first}"[:300]


def write_pngs(
    figures: Mapping[str, tuple[Any, str | os.PathLike[str]]],
    *,
    width: int = 1100,
    height: int = 600,
    notice: Callable[[str], None] | None = None,
) -> dict[str, Path]:
    """Write ``{name: (figure, path)}`` as PNG; returns the paths written.

    At the first failure (kaleido missing, no browser, a renderer error) nothing more is tried
    and ``notice`` (default: a line on stderr) gets one line saying why.
    """
    import sys

    say = notice or (lambda m: print(m, file=sys.stderr))
    why = png_unavailable()
    if why is not None:
        say(why)
        return {}
    written: dict[str, Path] = {}
    for name, (fig, path) in figures.items():
        try:
            fig.write_image(str(path), width=width, height=height)
        except Exception as exc:  # kaleido without a browser, a crashed renderer: the HTML stays the record
            say(_reason(exc))
            break
        written[name] = Path(path)
    return written
