"""Seconds spent in each phase of one cycle."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

PHASES: tuple[str, ...] = (
    "resample", "load", "fit", "learn", "calibrate", "forecast", "solve", "write",
)  # fmt: skip


class PhaseTimer:
    """Wall time per phase; every phase of :data:`PHASES` is reported (0 if it did not run).

    Phases nest exclusively: time inside an inner phase is not also counted for the outer
    one, so the phases add up to the cycle's duration.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = dict.fromkeys(PHASES, 0.0)
        self._stack: list[list[object]] = []  # [name, start] of the open phases

    def _credit_top(self, now: float) -> None:
        name, start = self._stack[-1]
        assert isinstance(name, str) and isinstance(start, float)
        self.seconds[name] = self.seconds.get(name, 0.0) + now - start

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        now = time.perf_counter()
        if self._stack:
            self._credit_top(now)
        self._stack.append([name, now])
        try:
            yield
        finally:
            now = time.perf_counter()
            self._credit_top(now)
            self._stack.pop()
            if self._stack:
                self._stack[-1][1] = now

    @property
    def total_s(self) -> float:
        return sum(self.seconds.values())
