"""A per-key rate limit: a token bucket for each API key (by its public id).

Each key may make ``rate_limit.burst`` requests at once and ``rate_limit.rps`` a second
on average after that; past it the API answers ``429`` problem+json with ``Retry-After``
(whole seconds until a token is back). A rate of 0 turns the limit off (load benchmarks
do). Requests without a valid key are not counted (they cost no more than their 401).

The buckets live in the process: with several replicas each allows the rate. The check
is a dict lookup and a few float operations, cheap enough for the ``/action`` fast path
(:mod:`service.api.fast_action`), which asks it as the app does.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from service.api.problem import ProblemError

#: Buckets kept at most; past it, full (idle) buckets are dropped first.
MAX_BUCKETS = 100_000


class RateLimiter:
    """Token buckets keyed by API key id.

    Parameters
    ----------
    rate_per_s : float
        Tokens added per second (requests per second on average); 0 turns the limit off.
    burst : int
        Bucket size: requests a key may make at once.
    clock : callable
        Monotonic seconds (tests pass a manual one).
    """

    def __init__(
        self,
        rate_per_s: float,
        burst: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rate_per_s = float(rate_per_s)
        self.burst = float(max(1, burst))
        self.clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # key → (tokens, at)
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        return self.rate_per_s > 0

    def take(self, key: str) -> float:
        """Take a token for ``key``: 0.0 if allowed, else the seconds until one is back."""
        rate = self.rate_per_s
        if rate <= 0:
            return 0.0
        now = self.clock()
        buckets = self._buckets
        # No lock: each update is one dict store. Two threads racing on one key may lose
        # one token's decrement (one request more let through), never refuse wrongly.
        found = buckets.get(key)
        if found is None:
            if len(buckets) >= MAX_BUCKETS:
                with self._lock:
                    self._forget_full(now)
            tokens = self.burst
        else:
            tokens = min(self.burst, found[0] + (now - found[1]) * rate)
        if tokens >= 1.0:
            buckets[key] = (tokens - 1.0, now)
            return 0.0
        buckets[key] = (tokens, now)
        return (1.0 - tokens) / rate

    def _forget_full(self, now: float) -> None:
        full = [
            k for k, (t, at) in self._buckets.items()
            if t + (now - at) * self.rate_per_s >= self.burst
        ]  # fmt: skip
        for k in full or list(self._buckets)[: len(self._buckets) // 2]:
            self._buckets.pop(k, None)

    def check(self, key: str) -> None:
        """:meth:`take`, raising the 429 problem when the key is over its rate."""
        wait = self.take(key)
        if wait > 0:
            raise too_many_requests(wait)


def too_many_requests(wait_s: float) -> ProblemError:
    """The 429 answer: retry after ``wait_s`` seconds (rounded up, at least 1)."""
    after = max(1, math.ceil(wait_s))
    return ProblemError(
        429,
        f"too many requests for this API key: retry in {after} s",
        slug="rate-limited",
        headers={"Retry-After": str(after)},
    )
