"""One clock abstraction for real time, replay and the accelerated demo.

Everything in the service that asks "what time is it?" — the API's default ``at``, the
ingest check for samples from the future, the scheduler's choice of the hour to run —
asks a :class:`Clock`, so the same code runs live, in a replay and in the demo.
Times are integer UTC epoch seconds, the database's unit.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

from controller.units import HOUR_S


class Clock(Protocol):
    """Source of the current time."""

    def now_ts(self) -> int:
        """Current time, integer UTC epoch seconds."""
        ...


class SystemClock:
    """Wall-clock time."""

    def now_ts(self) -> int:
        return int(time.time())


@dataclass
class ManualClock:
    """A clock that moves only when told to: replays and tests."""

    ts: int
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def now_ts(self) -> int:
        with self._lock:
            return self.ts

    def set(self, ts: int) -> None:
        with self._lock:
            self.ts = int(ts)

    def advance(self, seconds: int) -> int:
        with self._lock:
            self.ts += int(seconds)
            return self.ts


@dataclass
class AcceleratedClock:
    """Simulated time running ``speed`` times faster than the wall clock (the demo).

    ``start_ts`` is the simulated time at the moment the clock was created.
    """

    start_ts: int
    speed: float
    _wall0: float = field(default_factory=time.monotonic, repr=False)

    def __post_init__(self) -> None:
        if not self.speed > 0:
            raise ValueError(f"speed: must be positive, got {self.speed}")

    def now_ts(self) -> int:
        return int(self.start_ts + (time.monotonic() - self._wall0) * self.speed)


def hour_floor(ts: int) -> int:
    """Start of the UTC hour containing ``ts``."""
    return int(ts) // HOUR_S * HOUR_S
