"""User strings into HTML and plotly text, escaped: study names, labels, task names, notes.

Plotly renders a subset of HTML in every text it draws (titles, legends, hover labels, tick
labels, table cells, annotations), and :func:`~autorl.report.figures_to_html` writes headings
into our own page. So every string that comes from a user (a study name, a configuration
label, a dataset name, an error text) goes through :func:`escape_text` where it is put into
such text; our own markup (``<br>``, ``<sup>``) is added around it afterwards. Plotly turns
``&lt;`` back into ``<`` when it draws, so an escaped name shows exactly as typed.
"""

from __future__ import annotations

import html
from typing import Any

__all__ = ["escape_text", "figures_to_html"]


def escape_text(value: object) -> str:
    """``str(value)`` with ``&``, ``<`` and ``>`` as HTML entities.

    Quotes stay as they are: the result goes into text, never into an attribute, and plotly
    would show ``&#x27;`` for an apostrophe in some places.

    Example:
        >>> escape_text("<script>alert(1)</script>")
        '&lt;script&gt;alert(1)&lt;/script&gt;'
    """
    return html.escape(str(value), quote=False)


def figures_to_html(figures: list[tuple[str, Any]], *, title: str) -> str:
    """One self-contained page (plotly.js inlined once, so it opens offline).

    ``title`` and the headings are plain text (HTML-escaped here): a study called
    ``<script>…`` shows as that text. Plotly writes each figure's data as JSON with ``<``, ``>``
    and ``/`` escaped, so no figure text can close the page's script tags either.
    """
    safe_title = escape_text(title)
    parts = [f"<html><head><meta charset='utf-8'><title>{safe_title}</title></head><body><h1>{safe_title}</h1>"]
    for i, (heading, fig) in enumerate(figures):
        parts.append(f"<h2>{escape_text(heading)}</h2>")
        parts.append(fig.to_html(full_html=False, include_plotlyjs=(i == 0)))
    parts.append("</body></html>")
    return "\n".join(parts)
