"""The layout's promises: the controller library stands alone, the CLI answers."""

from __future__ import annotations

import subprocess
import sys

from typer.testing import CliRunner

from controller import __version__
from service.cli.main import _register, app


def test_controller_imports_without_service_web_or_database() -> None:
    code = (
        "import sys, controller\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'fastapi', 'sqlalchemy', 'service', 'starlette', 'alembic', 'uvicorn'})\n"
        "print(','.join(bad))\n"
        "sys.exit(1 if bad else 0)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, f"controller pulled in: {done.stdout.strip()}"


def test_cli_version_and_help() -> None:
    _register()
    runner = CliRunner()
    version = runner.invoke(app, ["--version"])
    assert version.exit_code == 0
    assert version.output.strip() == f"bldgctl {__version__}"
    helped = runner.invoke(app, ["--help"])
    assert helped.exit_code == 0
    assert "Usage" in helped.output
