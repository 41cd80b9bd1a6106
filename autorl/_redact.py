"""Passwords out of everything we print, log or store: :func:`redact_url`, :func:`redact_text`.

Lives at the bottom of the house (stdlib and SQLAlchemy only) so every stage may use it. A
storage URL such as ``postgresql://autorl:secret@db/autorl`` reaches output in error messages,
log lines, the ``inspect:`` hint of ``autorl optimize`` and the study's stored spec; each of
those goes through one of these functions, and the CLI's error printer passes every message
through :func:`redact_text`, which also catches URLs it was not told about by their shape
(``scheme://user:password@``).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

__all__ = ["MASK", "redact_text", "redact_url"]

MASK = "***"
"""What a password is replaced with (SQLAlchemy's own ``hide_password`` mask)."""

# scheme://user:password@ — the password runs to the last "@" before whitespace, so a
# password holding "@" or "/" is hidden whole (over-hiding a token is better than leaking).
_CREDENTIALS = re.compile(r"(?P<head>\b[A-Za-z][A-Za-z0-9+.\-]*://[^:/@\s]*:)(?P<password>[^@\s]+)@")


def redact_url(url: str) -> str:
    """``url`` with its password replaced by ``***`` (unchanged when it has none).

    SQLAlchemy URLs are rendered by SQLAlchemy itself
    (``make_url(url).render_as_string(hide_password=True)``); anything it cannot parse
    (an ``s3://key:secret@bucket`` address, a malformed URL) is masked by its shape.

    Example:
        >>> redact_url("postgresql+psycopg2://autorl:s3cret@db:5432/autorl")
        'postgresql+psycopg2://autorl:***@db:5432/autorl'
        >>> redact_url("sqlite:///studies/quickstart.db")
        'sqlite:///studies/quickstart.db'
    """
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError, TypeError):
        return _mask_shapes(url)
    if parsed.password is None:
        return _mask_shapes(url)  # nothing SQLAlchemy sees; a query string may still carry one
    return parsed.render_as_string(hide_password=True)


def redact_text(text: str, urls: Iterable[str] = ()) -> str:
    """``text`` with the password of every URL in it replaced by ``***``.

    Each of ``urls`` (say, the storage URL a command was given) is replaced wherever it occurs
    with its :func:`redact_url` form, its bare password too (a driver may quote it); then every
    other ``scheme://user:password@`` in the text is masked by its shape.

    Example:
        >>> redact_text("cannot open postgresql://u:secret@h/db (timeout)")
        'cannot open postgresql://u:***@h/db (timeout)'
    """
    out = text
    for url in urls:
        if not url:
            continue
        out = out.replace(url, redact_url(url))
        password = _password_of(url)
        if password and len(password) >= 4:  # a 1–3 character "password" would mask ordinary words
            out = out.replace(password, MASK)
    return _mask_shapes(out)


def _password_of(url: str) -> str | None:
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        password = make_url(url).password
    except (ArgumentError, ValueError, TypeError):
        match = _CREDENTIALS.search(url)
        return match.group("password") if match else None
    return None if password is None else str(password)


def _mask_shapes(text: str) -> str:
    return _CREDENTIALS.sub(lambda m: f"{m.group('head')}{MASK}@", text)
