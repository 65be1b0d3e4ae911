"""Running the ``lidia`` command in process."""

from __future__ import annotations

from typer.testing import CliRunner

from lidia_cli.main import app

runner = CliRunner()


def lidia(*args, env=None):
    return runner.invoke(app, [str(a) for a in args], env=env)
