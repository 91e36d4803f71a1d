"""``bldgctl cycle`` and ``bldgctl replay``: the hourly cycle from the command line.

``cycle`` runs one hour for one building now (the action and the phase timings are
printed as JSON); ``replay`` runs every hour of [from, to) in order, as a backfill or a
backtest, each hour using only the telemetry before it. Both work on the database
directly, so no daemon needs to run; re-running an hour never learns twice.
"""

from __future__ import annotations

import json

import typer

from controller.units import HOUR_S
from service.cli.app import app
from service.cli.common import fail, migrated_engine
from service.core.errors import NotFoundError
from service.core.settings import Settings
from service.core.timeutil import TimestampError, iso, parse_aware
from service.db.session import make_sessionmaker


def _when(option: str, text: str) -> int:
    try:
        return parse_aware(text)
    except TimestampError as exc:
        raise fail(f"{option}: {exc} (got {text!r})", code=2) from None


@app.command("cycle")
def cycle_command(
    building: str = typer.Option(..., "--building", help="Building id."),
    at: str | None = typer.Option(
        None, "--at", help="A time in the hour to plan, ISO 8601 with offset (default: now)."
    ),
) -> None:
    """Run the hourly cycle for one building and hour; print the outcome as JSON."""
    from service.core.clock import SystemClock, hour_floor
    from service.cycle.scheduling.runner import run_cycle

    at_ts = _when("--at", at) if at is not None else hour_floor(SystemClock().now_ts())
    settings = Settings()
    with migrated_engine(settings) as engine:
        try:
            outcome = run_cycle(
                make_sessionmaker(engine), building_id=building, at_ts=at_ts, settings=settings
            )
        except NotFoundError as exc:
            raise fail(str(exc)) from None
    body = {
        "building_id": outcome.building_id,
        "hour": iso(outcome.hour_ts),
        "source": outcome.source,
        "reason": outcome.reason,
        "param_version": outcome.param_version,
        "phases_s": {k: round(v, 4) for k, v in outcome.phases_s.items()},
        "learning": outcome.learning,
        "action": outcome.action_json(),
    }
    typer.echo(json.dumps(body, indent=2, allow_nan=False, default=str))


@app.command("replay")
def replay_command(
    building: str = typer.Option(..., "--building", help="Building id."),
    from_: str = typer.Option(..., "--from", help="First hour, ISO 8601 with offset."),
    to: str = typer.Option(..., "--to", help="End (exclusive), ISO 8601 with offset."),
) -> None:
    """Run the cycle for every hour of [from, to) in order; one line per hour."""
    from service.core.clock import ManualClock, hour_floor
    from service.cycle.scheduling.runner import run_cycle

    start = hour_floor(_when("--from", from_))
    end = _when("--to", to)
    if end <= start:
        raise fail("--to: must be later than --from", code=2)
    settings = Settings()
    clock = ManualClock(start)
    counts = {"mpc": 0, "fallback": 0}
    with migrated_engine(settings) as engine:
        factory = make_sessionmaker(engine)
        for hour in range(start, end, HOUR_S):
            # The run is stamped as the live cycle would have been, at :minute past.
            clock.set(hour + settings.cycle.minute * 60)
            try:
                outcome = run_cycle(
                    factory, building_id=building, at_ts=hour, settings=settings, clock=clock
                )
            except NotFoundError as exc:
                raise fail(str(exc)) from None
            counts[outcome.source] += 1
            version = "-" if outcome.param_version is None else str(outcome.param_version)
            typer.echo(
                f"{iso(hour)}  {outcome.source:8s}  v{version:>4s}  "
                f"{outcome.total_s:6.2f} s  {outcome.reason}"
            )
    typer.echo(f"{counts['mpc']} mpc, {counts['fallback']} fallback hour(s)")
