"""``bldgctl keys``: create, revoke and list API keys, directly on the database.

``keys create`` is how an operator gets the first key: it needs no running daemon.
The key is printed once, as the last line of stdout; only its hash is stored.
"""

from __future__ import annotations

import typer

from service.cli.app import app
from service.cli.common import fail, migrated_engine
from service.core.errors import InvalidError, NotFoundError
from service.core.timeutil import iso
from service.db.session import make_sessionmaker, session_scope
from service.repo.keys import ROLES, create_key, list_keys, revoke_key

keys_app = typer.Typer(help="API keys (gateway, homeowner, operator).", no_args_is_help=True)
app.add_typer(keys_app, name="keys")


@keys_app.command("create")
def create_command(
    role: str = typer.Option("", "--role", help=f"One of {', '.join(ROLES)}."),
    building: str | None = typer.Option(
        None, "--building", help="Building the key acts on (operators: omit for all)."
    ),
    label: str | None = typer.Option(None, "--label", help="A note, e.g. who holds the key."),
) -> None:
    """Create a key and print it once (last line of stdout)."""
    if role not in ROLES:
        raise fail(f"--role must be one of {', '.join(ROLES)}", code=2)
    with migrated_engine() as engine, session_scope(make_sessionmaker(engine)) as session:
        try:
            row, token = create_key(session, role=role, building_id=building, label=label)
        except (InvalidError, NotFoundError) as exc:
            raise fail(str(exc)) from None
        scope = f"building {building}" if building else "all buildings"
        typer.echo(f"created {role} key {row.id} for {scope}; store it now, it is not shown again:")
        typer.echo(token)


@keys_app.command("revoke")
def revoke_command(
    key_id: str = typer.Argument(..., help="The key id (from `keys list`)."),
) -> None:
    """Revoke a key: it is refused from then on."""
    with migrated_engine() as engine, session_scope(make_sessionmaker(engine)) as session:
        try:
            row = revoke_key(session, key_id=key_id)
        except NotFoundError as exc:
            raise fail(str(exc)) from None
        typer.echo(f"revoked key {row.id} ({row.role})")


@keys_app.command("list")
def list_command(
    active: bool = typer.Option(False, "--active", help="Only keys not revoked."),
    limit: int = typer.Option(1000, "--limit", min=1, help="Most keys listed."),
    offset: int = typer.Option(0, "--offset", min=0, help="Keys skipped first (paging)."),
) -> None:
    """List keys, oldest first: id, role, building, label, created, revoked (never the
    secret); at most ``--limit``, then how to list the next ones."""
    with migrated_engine() as engine, session_scope(make_sessionmaker(engine)) as session:
        found = list_keys(session, active_only=active, limit=limit + 1, offset=offset)
        rows, more = found[:limit], len(found) > limit
        typer.echo(f"{'id':<14}{'role':<11}{'building':<20}{'created':<22}{'revoked':<22}label")
        for r in rows:
            revoked = iso(r.revoked_ts) if r.revoked_ts else "-"
            building = r.building_id or "*"
            typer.echo(
                f"{r.id:<14}{r.role:<11}{building:<20}{iso(r.created_ts):<22}{revoked:<22}"
                f"{r.label or ''}"
            )
        if more:
            typer.echo(f"… more keys: list them with --offset {offset + limit}")
