"""Backup and restore of a SQLite database, and the pre-migration copy ``serve`` makes.

:func:`backup` uses SQLite's online backup API in one step: it reads one consistent
snapshot (a read transaction, which in WAL mode never blocks the daemon's writers), so
the copy holds every transaction committed before it began, and none half. The copy is
written beside its destination, checked (``PRAGMA integrity_check``), synced and only
then renamed into place: a crash mid-backup never leaves a partial file under the name.

:func:`restore` refuses a file that is not a bldgctl database or is from a newer schema
(a revision this version's migrations do not know), and refuses to run while a daemon
uses the database: ``serve`` holds a shared lock on ``<database>.daemon.lock`` and every
scheduler (``serve``, ``worker``) the exclusive ``<database>.scheduler.lock``
(:mod:`service.cycle.scheduling.leader`). The database it replaces is kept, renamed
``<database>.before-restore-<UTC time>``.

PostgreSQL has its own tools: :data:`PG_DUMP_HINT`.
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
import time
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from alembic.script import ScriptDirectory
from alembic.util.exc import CommandError

from service.db.engine import sqlite_path
from service.db.migrate import alembic_config

SQLITE_MAGIC = b"SQLite format 3\x00"
#: Tables every bldgctl database has (with ``alembic_version``).
REQUIRED_TABLES = frozenset({"alembic_version", "buildings", "telemetry", "param_versions"})
PG_DUMP_HINT = (
    "on PostgreSQL use its own tools: pg_dump --format=custom --file PATH DATABASE_URL "
    "(add --schema NAME for a deployment in a schema of its own), and pg_restore "
    "--clean --if-exists --dbname DATABASE_URL PATH with the daemon stopped; "
    "see docs/reliability.md"
)


class BackupError(RuntimeError):
    """A backup or restore was refused or failed; the message says why (one line)."""


@dataclass(frozen=True)
class BackupInfo:
    """A checked copy: where, its schema revision, its size and its samples."""

    path: Path
    revision: str
    size_bytes: int
    telemetry_rows: int


def _stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


def _sqlite_file(url: str, what: str) -> Path:
    path = sqlite_path(url)
    if path is None:
        if url.startswith("sqlite"):
            raise BackupError(f"{what}: an in-memory SQLite database has no file")
        raise BackupError(f"{what}: {PG_DUMP_HINT}")
    return path


def _sync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def inspect_file(path: Path) -> tuple[str, int]:
    """(schema revision, telemetry rows) of a bldgctl SQLite file, read-only; BackupError
    when it is not one, is damaged, or is from a newer schema than this bldgctl knows."""
    try:
        with path.open("rb") as handle:
            magic = handle.read(len(SQLITE_MAGIC))
    except OSError as exc:
        raise BackupError(f"{path}: cannot read: {exc.strerror}") from None
    if magic != SQLITE_MAGIC:
        raise BackupError(f"{path}: not a SQLite database, so not a bldgctl database")
    try:
        with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as conn:
            check = conn.execute("PRAGMA integrity_check").fetchall()
            if check != [("ok",)]:
                raise BackupError(f"{path}: fails SQLite's integrity check: {check[0][0]}")
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
            missing = REQUIRED_TABLES - tables
            if missing:
                raise BackupError(
                    f"{path}: not a bldgctl database (no table {', '.join(sorted(missing))})"
                )
            revs = [str(r[0]) for r in conn.execute("SELECT version_num FROM alembic_version")]
            rows = int(conn.execute("SELECT count(*) FROM telemetry").fetchone()[0])
    except sqlite3.DatabaseError as exc:
        raise BackupError(f"{path}: not a readable SQLite database: {exc}") from None
    if len(revs) != 1:
        raise BackupError(f"{path}: not a bldgctl database (schema revision {revs or 'none'})")
    scripts = ScriptDirectory.from_config(alembic_config())
    try:
        known = scripts.get_revision(revs[0]) is not None
    except CommandError:
        known = False
    if not known:
        raise BackupError(
            f"{path}: from a newer schema (revision {revs[0]!r}; this bldgctl knows up to "
            f"{scripts.get_current_head()!r}): restore it with the bldgctl that wrote it"
        )
    return revs[0], rows


def _copy(source: Path, dest: Path, *, busy_timeout_ms: int) -> None:
    """SQLite's backup API, one step (one snapshot), into ``dest`` (a new file)."""
    src = sqlite3.connect(source, timeout=busy_timeout_ms / 1000)
    try:
        dst = sqlite3.connect(dest)
        try:
            src.backup(dst, pages=-1)
            # The copy is a plain file: no -wal beside it to be lost when it is moved.
            dst.execute("PRAGMA journal_mode=DELETE").fetchall()
        finally:
            dst.close()
    finally:
        src.close()
    with dest.open("rb+") as handle:
        os.fsync(handle.fileno())


def backup(url: str, dest: Path, *, busy_timeout_ms: int = 5000) -> BackupInfo:
    """Write a consistent, checked copy of the SQLite database of ``url`` to ``dest``
    (which must not exist) while the daemon may serve and ingest (module docstring)."""
    source = _sqlite_file(url, "backup")
    if not source.exists():
        raise BackupError(f"backup: {source} does not exist")
    if dest.exists():
        raise BackupError(f"backup: {dest} already exists; choose a new name")
    if not dest.parent.is_dir():
        raise BackupError(f"backup: directory {dest.parent} does not exist")
    partial = dest.with_name(f".{dest.name}.partial")
    partial.unlink(missing_ok=True)
    try:
        _copy(source, partial, busy_timeout_ms=busy_timeout_ms)
        revision, rows = inspect_file(partial)
        partial.replace(dest)
        _sync_dir(dest.parent)
    except sqlite3.Error as exc:
        raise BackupError(f"backup: {exc}") from None
    finally:
        partial.unlink(missing_ok=True)
    return BackupInfo(dest, revision, dest.stat().st_size, rows)


def _try_lock(path: Path, mode: int) -> IO[str] | None:
    handle = open(path, "a+")  # noqa: SIM115 - returned to the caller, who closes it
    try:
        fcntl.flock(handle, mode | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        return None
    return handle


def daemon_lock_path(database: Path) -> Path:
    return database.with_name(database.name + ".daemon.lock")


@contextmanager
def daemon_lock(url: str) -> Iterator[None]:
    """Held (shared) by ``serve`` while it runs, so that :func:`restore` sees it."""
    path = sqlite_path(url)
    if path is None or not path.parent.is_dir():
        yield
        return
    handle = open(daemon_lock_path(path), "a+")  # noqa: SIM115 - held for the block
    try:
        fcntl.flock(handle, fcntl.LOCK_SH)
        yield
    finally:
        handle.close()


@contextmanager
def no_daemon(database: Path) -> Iterator[None]:
    """Hold both daemon locks exclusively for the block, or BackupError if one is held."""
    held: list[IO[str]] = []
    try:
        for lock in (
            daemon_lock_path(database),
            database.with_name(database.name + ".scheduler.lock"),
        ):
            handle = _try_lock(lock, fcntl.LOCK_EX)
            if handle is None:
                raise BackupError(
                    f"restore: a bldgctl daemon runs on {database} (lock {lock} is held): "
                    "stop it first"
                )
            held.append(handle)
        yield
    finally:
        for handle in held:
            handle.close()


def restore(
    url: str, source: Path, *, busy_timeout_ms: int = 5000
) -> tuple[BackupInfo, Path | None]:
    """Replace the SQLite database of ``url`` by the checked copy ``source``; returns
    (what was restored, where the replaced database was kept, None if there was none).
    An older schema is fine: the next ``serve`` (or ``db upgrade``) migrates it."""
    target = _sqlite_file(url, "restore")
    if not source.exists():
        raise BackupError(f"restore: {source} does not exist")
    if source.resolve() == target.resolve():
        raise BackupError(f"restore: {source} is the database itself")
    revision, rows = inspect_file(source)
    if not target.parent.is_dir():
        raise BackupError(f"restore: directory {target.parent} does not exist")
    with no_daemon(target):
        partial = target.with_name(f".{target.name}.restoring")
        partial.unlink(missing_ok=True)
        try:
            _copy(source, partial, busy_timeout_ms=busy_timeout_ms)
            kept: Path | None = None
            if target.exists():
                kept = target.with_name(f"{target.name}.before-restore-{_stamp()}")
                for suffix in ("", "-wal", "-shm"):
                    old = Path(f"{target}{suffix}")
                    if old.exists():
                        old.replace(Path(f"{kept}{suffix}"))
            partial.replace(target)
            _sync_dir(target.parent)
        except sqlite3.Error as exc:
            raise BackupError(f"restore: {exc}") from None
        finally:
            partial.unlink(missing_ok=True)
    return BackupInfo(target, revision, target.stat().st_size, rows), kept


def backup_before_migration(url: str, head: str, *, busy_timeout_ms: int = 5000) -> Path | None:
    """``serve``'s copy of a SQLite database that is about to be migrated: to
    ``<database>.<revision>-<UTC time>.bak`` when its revision is not ``head``. None
    when nothing is migrated (a new database, one at head, or PostgreSQL)."""
    path = sqlite_path(url)
    if path is None or not path.exists() or path.stat().st_size == 0:
        return None
    try:
        with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as conn:
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
            if "alembic_version" not in tables:
                return None
            row = conn.execute("SELECT version_num FROM alembic_version").fetchone()
    except sqlite3.DatabaseError:
        return None  # the migration reports it
    if row is None or str(row[0]) == head:
        return None
    dest = path.with_name(f"{path.name}.{row[0]}-{_stamp()}.bak")
    return backup(url, dest, busy_timeout_ms=busy_timeout_ms).path


__all__ = [
    "PG_DUMP_HINT",
    "BackupError",
    "BackupInfo",
    "backup",
    "backup_before_migration",
    "daemon_lock",
    "inspect_file",
    "restore",
]
