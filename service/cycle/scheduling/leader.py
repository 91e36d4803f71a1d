"""Who runs an hour's cycle when several processes schedule it.

PostgreSQL: replicas elect a leader per (hour, shard of buildings) with a
transaction-level advisory lock, ``pg_try_advisory_xact_lock``, taken on a connection of
its own whose transaction stays open while the leader runs that shard's hour. The lock
goes with the transaction: when the leader finishes, or dies (``kill -9``: the server
ends its session), another replica takes the lock, finds in ``cycle_runs`` what is left
and runs only that. Writes are keyed by (building, hour), so a repeat could never add a
second run row; the lock makes sure the hour is not computed twice either.

SQLite: one file cannot be shared by replicas, so a second scheduler on the same file is
refused outright: :class:`SchedulerFileLock` holds an exclusive ``fcntl.flock`` on
``<database>.scheduler.lock`` for the life of the process.
"""

from __future__ import annotations

import fcntl
import os
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from sqlalchemy import Engine, text

from controller.units import HOUR_S
from service.db.engine import sqlite_path

#: First key of every advisory lock of bldgctl ("bldg") in the schema ``public``, so
#: other users of the same database do not collide with ours.
LOCK_NAMESPACE = 0x626C6467  # fits a signed int4


class SchedulerLockedError(RuntimeError):
    """Another scheduler already runs on this SQLite database."""


def shard_of(building_id: str, shards: int) -> int:
    """The shard (0 … shards-1) of a building: a stable hash of its id (CRC-32)."""
    return zlib.crc32(building_id.encode()) % max(1, shards)


def lock_namespace(schema: str) -> int:
    """The first (int4) key of the advisory locks of the deployment in ``schema``.

    Advisory locks belong to the database, not to a schema: two deployments in two
    schemas of one database (staging beside production, or concurrent test runs) would
    otherwise take each other's hours. ``public`` keeps :data:`LOCK_NAMESPACE`.
    """
    if schema == "public":
        return LOCK_NAMESPACE
    return (LOCK_NAMESPACE ^ zlib.crc32(schema.encode())) & 0x7FFFFFFF


def lock_key(hour_ts: int, shard: int, shards: int) -> int:
    """The second (int4) key of the advisory lock of ``(hour, shard)``."""
    return ((hour_ts // HOUR_S) * max(1, shards) + shard) % (1 << 31)


@contextmanager
def lead(engine: Engine, hour_ts: int, shard: int = 0, shards: int = 1) -> Iterator[bool]:
    """Try to become the leader of ``(hour, shard)``; yields whether this process is.

    On PostgreSQL the lock is held until the block ends (or the process dies). On any
    other database this process is always the leader (see :class:`SchedulerFileLock`).
    """
    if engine.dialect.name != "postgresql":
        yield True
        return
    with engine.connect() as conn, conn.begin():
        # The schema the deployment's tables resolve to (its search_path's first).
        schema = conn.execute(text("SELECT current_schema()")).scalar_one()
        got = conn.execute(
            text("SELECT pg_try_advisory_xact_lock(:ns, :key)"),
            {"ns": lock_namespace(str(schema)), "key": lock_key(hour_ts, shard, shards)},
        ).scalar_one()
        yield bool(got)


class SchedulerFileLock:
    """An exclusive lock on ``<database>.scheduler.lock`` held while the scheduler lives.

    :meth:`acquire` raises :class:`SchedulerLockedError` when another process holds it;
    the kernel releases it when this process ends, however it ends.
    """

    def __init__(self, database: Path) -> None:
        self.path = database.with_name(database.name + ".scheduler.lock")
        self._file: IO[str] | None = None

    def acquire(self) -> None:
        handle = open(self.path, "a+")  # noqa: SIM115 - held open for the process lifetime
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise SchedulerLockedError(
                f"another scheduler already runs on this SQLite database (lock {self.path} "
                f"held by {holder}); SQLite supports one scheduler: stop it, run this one "
                "with --no-scheduler, or move the fleet to PostgreSQL"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}\n")
        handle.flush()
        self._file = handle

    def release(self) -> None:
        if self._file is not None:
            fcntl.flock(self._file, fcntl.LOCK_UN)
            self._file.close()
            self._file = None


@contextmanager
def single_scheduler(url: str) -> Iterator[None]:
    """Hold the SQLite scheduler lock of ``url`` for the block (nothing for PostgreSQL)."""
    path = sqlite_path(url)
    if path is None:
        yield
        return
    lock = SchedulerFileLock(path)
    lock.acquire()
    try:
        yield
    finally:
        lock.release()


__all__ = [
    "LOCK_NAMESPACE",
    "SchedulerFileLock",
    "SchedulerLockedError",
    "lead",
    "lock_key",
    "shard_of",
    "single_scheduler",
    "sqlite_path",
]
