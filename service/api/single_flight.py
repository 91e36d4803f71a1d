"""Concurrent cache misses of one key share one load in the threadpool ("single flight").

Under load, an expired or invalidated cache entry is missed by every connection at once;
without this each would read the database in its own worker thread (64 connections:
64 reads, competing for the GIL, instead of one).
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

from starlette.concurrency import run_in_threadpool

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class AbandonedError(Exception):
    """The request that was loading for the others was cancelled."""


class SingleFlight(Generic[K, V]):
    """Loads in flight by key; thread-safe to :meth:`drop` from any thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._loading: dict[K, asyncio.Future[V]] = {}

    def __len__(self) -> int:
        return len(self._loading)

    async def run(self, key: K, load: Callable[[], V], on_loaded: Callable[[V], None]) -> V:
        """``load()`` in the threadpool, or the result of the same key's load in flight.

        ``on_loaded`` runs (in the loop) with the result of a load this call started,
        before the waiters get it: the cache stores it there. ``load``'s exception reaches
        every waiter; a waiter whose loader was cancelled loads by itself.
        """
        loop = asyncio.get_running_loop()
        with self._lock:
            future = self._loading.get(key)
            if future is not None and future.get_loop() is not loop:
                future = None  # left by another event loop (tests): not awaitable here
            owner = future is None
            if future is None:
                future = loop.create_future()
                self._loading[key] = future
        if not owner:
            try:
                return await asyncio.shield(future)
            except AbandonedError:
                return await run_in_threadpool(load)
        try:
            value = await run_in_threadpool(load)
        except BaseException as exc:
            self._forget(key, future)
            future.set_exception(exc if isinstance(exc, Exception) else AbandonedError())
            future.exception()  # retrieved: no "never retrieved" log when nobody waited
            raise
        self._forget(key, future)
        on_loaded(value)
        future.set_result(value)
        return value

    def drop(self, keep: Callable[[K], bool] | None = None) -> None:
        """Forget loads in flight (those ``keep`` rejects; all without it): later misses
        load afresh, while requests already waiting keep theirs."""
        with self._lock:
            if keep is None:
                self._loading.clear()
            else:
                for key in [k for k in self._loading if not keep(k)]:
                    del self._loading[key]

    def _forget(self, key: K, future: asyncio.Future[V]) -> None:
        with self._lock:
            if self._loading.get(key) is future:
                del self._loading[key]
