"""``bldgctl db``: database maintenance."""

from __future__ import annotations

import typer
from sqlalchemy.exc import SQLAlchemyError

from service.cli.app import app
from service.cli.common import engine_or_exit, fail
from service.core.settings import Settings
from service.db.migrate import MigrationError, current_revision, upgrade

db_app = typer.Typer(help="Database maintenance.", no_args_is_help=True)
app.add_typer(db_app, name="db")


@db_app.command("upgrade")
def upgrade_command(
    revision: str = typer.Argument("head", help="Target revision (default: the newest)."),
) -> None:
    """Create or migrate the database named by BLDGCTL_DATABASE_URL."""
    engine = engine_or_exit(Settings())
    try:
        upgrade(engine, revision)
        typer.echo(f"database at revision {current_revision(engine)}")
    except (MigrationError, SQLAlchemyError) as exc:
        raise fail(str(exc)) from None
    finally:
        engine.dispose()
