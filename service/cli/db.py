"""``bldgctl db``: database maintenance."""

from __future__ import annotations

import typer
from sqlalchemy.exc import ArgumentError, SQLAlchemyError

from service.cli.main import app
from service.db.engine import make_engine
from service.db.migrate import MigrationError, current_revision, upgrade
from service.settings import Settings

db_app = typer.Typer(help="Database maintenance.", no_args_is_help=True)
app.add_typer(db_app, name="db")


def fail(message: str, code: int = 1) -> typer.Exit:
    """Print a one-line error on stderr and return the Exit to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


@db_app.command("upgrade")
def upgrade_command(
    revision: str = typer.Argument("head", help="Target revision (default: the newest)."),
) -> None:
    """Create or migrate the database named by BLDGCTL_DATABASE_URL."""
    try:
        engine = make_engine(Settings().database_url)
    except (ArgumentError, ValueError, ImportError) as exc:
        raise fail(f"bad database URL: {exc}") from None
    try:
        upgrade(engine, revision)
        typer.echo(f"database at revision {current_revision(engine)}")
    except (MigrationError, SQLAlchemyError) as exc:
        raise fail(str(exc).splitlines()[0]) from None
    finally:
        engine.dispose()
