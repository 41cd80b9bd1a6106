"""Storage passwords never reach output: autorl._redact and the CLI's one exit point for errors."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from autorl._redact import redact_text, redact_url
from autorl.cli._app import cli_errors, print_json
from autorl.errors import AutorlError


@pytest.mark.parametrize(
    ("url", "shown"),
    [
        ("postgresql://u:secret@h/db", "postgresql://u:***@h/db"),
        ("postgresql+psycopg2://autorl:p%40ss@db:5432/autorl", "postgresql+psycopg2://autorl:***@db:5432/autorl"),
        ("postgresql://autorl@db/autorl", "postgresql://autorl@db/autorl"),
        ("sqlite:///studies/quickstart.db", "sqlite:///studies/quickstart.db"),
        ("s3://AKIAKEY:verysecret@bucket/prefix", "s3://AKIAKEY:***@bucket/prefix"),
    ],
)
def test_redact_url_hides_only_the_password(url: str, shown: str) -> None:
    assert redact_url(url) == shown
    assert "secret" not in redact_url(url) and "p%40ss" not in redact_url(url)


def test_redact_text_masks_known_urls_their_bare_passwords_and_any_url_shaped_credentials() -> None:
    url = "postgresql://u:hunter22@h/db"
    text = f"cannot open {url}: driver said 'password hunter22 rejected'; also mysql://a:b0b@x/y"
    out = redact_text(text, [url])
    assert out == "cannot open postgresql://u:***@h/db: driver said 'password *** rejected'; also mysql://a:***@x/y"
    assert redact_text(out, [url]) == out  # idempotent
    assert redact_text("user@example.com http://host:8080/path") == "user@example.com http://host:8080/path"


def _app_raising(message: str) -> typer.Typer:
    app = typer.Typer()

    @app.command()
    @cli_errors
    def boom() -> None:
        raise AutorlError(message)

    @app.command()
    def dump() -> None:
        print_json({"storage": "postgresql://u:secret@h/db"})

    return app


def test_cli_errors_print_urls_without_their_password() -> None:
    res = CliRunner().invoke(_app_raising("no study 'x' in postgresql://u:secret@h/db"), ["boom"])
    assert res.exit_code == 2
    assert res.stderr == "error: no study 'x' in postgresql://u:***@h/db\n"
    assert "secret" not in res.output


def test_json_output_hides_url_passwords() -> None:
    res = CliRunner().invoke(_app_raising("unused"), ["dump"])
    assert res.exit_code == 0, res.output
    assert '"storage": "postgresql://u:***@h/db"' in res.stdout and "secret" not in res.stdout
