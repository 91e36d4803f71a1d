"""Refresh-ahead for the API's in-process caches: renew a hot entry before it expires.

An entry that expires under load sends every request in flight to the database at
once: they wait for one load (single flight), but they all wait. Under load the two
caches' expiries set the p99 latency of ``/action`` (``bench/api_load.py``; the figures
are in docs/scaling.md). So a cache hit in the last part of an
entry's life (after :data:`REFRESH_FRACTION` of its TTL) also starts one background
reload of it, in the threadpool; the entry is served, fresh, meanwhile, and replaced
when the reload lands. Nothing older than the TTL is ever served: a reload that has not
landed by then leaves the next request to load, as without refresh-ahead.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

from starlette.concurrency import run_in_threadpool

K = TypeVar("K", bound=Hashable)
log = logging.getLogger("bldgctl.refresh_ahead")

# A hit after this fraction of an entry's TTL starts its background reload.
REFRESH_FRACTION = 0.75


class BackgroundRefresh(Generic[K]):
    """At most one background reload per key, started from the event loop's thread.

    Thread-safe; a call from a thread without a running event loop starts nothing (the
    entry then expires as it would have).
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._lock = threading.Lock()
        self._running: set[K] = set()
        self._tasks: set[asyncio.Task[None]] = set()  # strong references until done
        self.started = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._running)

    def start(self, key: K, reload: Callable[[], None]) -> bool:
        """Run ``reload()`` in the threadpool unless ``key``'s reload is already running;
        False when there is no running event loop here (nothing started)."""
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return False
        with self._lock:
            if key in self._running:
                return True
            self._running.add(key)
            self.started += 1
        task = loop.create_task(self._run(key, reload))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return True

    async def _run(self, key: K, reload: Callable[[], None]) -> None:
        try:
            await run_in_threadpool(reload)
        except Exception as exc:  # the entry expires as usual: the next request loads it
            # The type only: a key check's error must not put anything of a key in the log.
            log.warning("background reload of the %s cache failed: %s", self.name,
                        type(exc).__name__)  # fmt: skip
        finally:
            with self._lock:
                self._running.discard(key)
