"""``bldgctl worker``: the hourly scheduler without the HTTP API (split deployments).

Live, it runs :class:`~service.cycle.scheduling.scheduler.HourlyScheduler` on the wall clock and
writes a heartbeat file (the time, every ``--heartbeat-s`` seconds, while the scheduler
runs and the database answers); ``bldgctl worker --check`` exits 0 only when that file is
fresh, which is the container healthcheck. With ``--from``/``--to`` it replays the hours
of that range in order and exits: each hour under the same leadership as live, and when
another replica leads an hour it waits for it to finish (or die) before moving on.

Several workers on one PostgreSQL share the work by advisory locks (per hour, or per
shard with ``BLDGCTL_CYCLE_SHARDS``); on SQLite a second scheduler is refused.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path
from types import FrameType

import typer
from sqlalchemy import text

from controller.units import HOUR_S
from service.cli.app import app
from service.cli.common import fail, migrated_engine
from service.core.settings import Settings
from service.core.timeutil import TimestampError, iso, parse_aware

log = logging.getLogger("bldgctl.worker")
DEFAULT_HEARTBEAT = Path("/tmp/bldgctl-worker.heartbeat")


def _when(option: str, value: str) -> int:
    try:
        return parse_aware(value)
    except TimestampError as exc:
        raise fail(f"{option}: {exc} (got {value!r})", code=2) from None


def heartbeat_age_s(path: Path) -> float | None:
    """Seconds since the heartbeat file was written (None: there is none)."""
    try:
        return time.time() - float(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


@app.command("worker")
def worker_command(
    replay_from: str | None = typer.Option(
        None, "--from", help="Replay from this hour (ISO 8601 with offset), then exit."
    ),
    replay_to: str | None = typer.Option(None, "--to", help="End of the replay (exclusive)."),
    heartbeat_file: Path = typer.Option(
        DEFAULT_HEARTBEAT,
        "--heartbeat-file",
        envvar="BLDGCTL_WORKER_HEARTBEAT_FILE",
        help="Where the live worker writes its heartbeat.",
    ),
    heartbeat_s: float = typer.Option(15.0, "--heartbeat-s", min=0.1, help="Heartbeat period."),
    check: bool = typer.Option(
        False, "--check", help="Exit 0 if the heartbeat is fresh (3 periods), else 1."
    ),
) -> None:
    """Run the hourly cycles of every building, without serving the API."""
    if check:
        age = heartbeat_age_s(heartbeat_file)
        if age is None or age > 3 * heartbeat_s:
            raise fail(f"worker unhealthy: heartbeat {heartbeat_file} age {age}")
        typer.echo(f"worker healthy: heartbeat {age:.0f} s old")
        return
    settings = Settings()
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from service.cycle.scheduling.leader import SchedulerLockedError, single_scheduler

    try:
        with single_scheduler(settings.database_url):
            if (replay_from is None) != (replay_to is None):
                raise fail("--from and --to go together", code=2)
            if replay_from is not None and replay_to is not None:
                _replay(settings, _when("--from", replay_from), _when("--to", replay_to))
            else:
                _live(settings, heartbeat_file, heartbeat_s)
    except SchedulerLockedError as exc:
        raise fail(str(exc)) from None


def _replay(settings: Settings, start: int, end: int) -> None:
    from service.core.clock import ManualClock, hour_floor
    from service.cycle.scheduling.runner import building_ids
    from service.cycle.scheduling.scheduler import HourlyScheduler
    from service.db.session import make_sessionmaker

    start = hour_floor(start)
    if end <= start:
        raise fail("--to: must be later than --from", code=2)
    with migrated_engine(settings) as engine:
        factory = make_sessionmaker(engine)
        clock = ManualClock(start)
        sched = HourlyScheduler(
            factory, settings, clock, minute=settings.cycle.minute, serves_api=False
        )
        try:
            for hour in range(start, end, HOUR_S):
                clock.set(hour + settings.cycle.minute * 60)
                while True:
                    _, elsewhere = sched.run_hour(hour, building_ids(factory))
                    if not elsewhere:
                        break
                    time.sleep(min(1.0, settings.cycle.poll_s))  # another replica leads
                typer.echo(f"{iso(hour)} done")
        finally:
            sched.shutdown()  # its child process, with cycle_in_child_process=true


def _live(settings: Settings, heartbeat_file: Path, period_s: float) -> None:
    from service.core.clock import SystemClock
    from service.cycle.scheduling.scheduler import HourlyScheduler
    from service.db.session import make_sessionmaker

    stop = threading.Event()

    def _stop(_sig: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    with migrated_engine(settings) as engine:
        factory = make_sessionmaker(engine)
        sched = HourlyScheduler(
            factory, settings, SystemClock(), minute=settings.cycle.minute,
            catch_up_hours=settings.cycle.catch_up_hours, serves_api=False,
        )  # fmt: skip
        sched.start()
        log.info("worker running (database %s)", settings.database_url.split("@")[-1])
        try:
            while not stop.is_set():
                try:
                    with engine.connect() as conn:
                        conn.execute(text("SELECT 1"))
                    if sched.running:
                        heartbeat_file.write_text(f"{time.time():.0f}\n")
                except Exception as exc:  # the healthcheck reports it through the file's age
                    log.warning("heartbeat skipped: %s", exc)
                stop.wait(period_s)
        finally:
            sched.shutdown()
            heartbeat_file.unlink(missing_ok=True)
