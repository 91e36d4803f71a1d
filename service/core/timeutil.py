"""ISO 8601 at the API's edge, integer UTC epoch seconds inside."""

from __future__ import annotations

from datetime import UTC, datetime

#: Instants the API accepts: [1970-01-01, 2100-01-01) UTC. Anything else is a typo or a
#: unit mix-up, not data, and beyond it the calendar arithmetic of plans overflows.
EARLIEST_TS = 0
LATEST_TS = 4_102_444_800


def in_range(ts: int) -> bool:
    """Whether ``ts`` lies in [EARLIEST_TS, LATEST_TS)."""
    return EARLIEST_TS <= ts < LATEST_TS


class TimestampError(ValueError):
    """A timestamp that is not ISO 8601 or has no UTC offset."""


def parse_aware(text: str) -> int:
    """Epoch seconds (floored) of an ISO 8601 timestamp that carries an offset or ``Z``."""
    try:
        moment = datetime.fromisoformat(text)
    except (TypeError, ValueError):
        raise TimestampError("must be an ISO 8601 timestamp") from None
    if moment.tzinfo is None or moment.utcoffset() is None:
        raise TimestampError("must carry a UTC offset (e.g. Z or +01:00)")
    return to_epoch(moment)


def to_epoch(moment: datetime) -> int:
    """Epoch seconds of an aware datetime, floored to the second."""
    if moment.tzinfo is None:
        raise TimestampError("must carry a UTC offset (e.g. Z or +01:00)")
    return int(moment.timestamp() // 1)


def iso(ts: int) -> str:
    """``2024-01-01T00:00:00Z`` for epoch seconds ``ts``."""
    return datetime.fromtimestamp(int(ts), UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
