"""In-process cache of ``/action`` responses: the serialized body and its ETag.

An entry is the answer of :func:`service.actions.current_action_span` for one building,
UTC hour and carry-over setting, kept with the span ``[lo, hi)`` of request times over
which that answer is exact (it can change inside an hour: a hold ending at :30). It is
served only while the request's "now" lies in that span and for at most ``ttl_s``
seconds of wall time, and dropped at once when this process changes anything the
action reads (:mod:`service.plan_events`). Another process's change (a replica, a CLI)
is seen when the entry expires, after at most ``ttl_s``. A hit late in an entry's life
reloads it in the background (:mod:`service.api.refresh_ahead`), so that a polled entry
is renewed before it expires rather than missed by every connection at once.

Races: a miss reads the database while a writer may commit. Each miss takes a
*generation* before reading; a change notice bumps it, and an answer read before the
notice is never stored (it still goes to the requests that were waiting for it, which
were concurrent with the write). Reloads (a notice's, or one ahead of expiry) count the
notices *per building*: one replaces any entry read before its notice, whatever other
reloads are under way, so an entry is never dropped between two answers, and notices for
other buildings do not void it. Concurrent misses of one key share one load
(single flight), so a change notice under load costs one database read, not one per
connection.
"""

from __future__ import annotations

import logging
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from starlette.concurrency import run_in_threadpool

from service import plan_events
from service.api.refresh_ahead import REFRESH_FRACTION, BackgroundRefresh
from service.api.single_flight import SingleFlight
from service.core.clock import hour_floor

Key = tuple[str, int, int]  # (building id, UTC hour start, carry-over hours)
Reload = Callable[[str, int], "CachedAction"]  # (building id, carry-over h) → answer now
log = logging.getLogger("bldgctl.action_cache")


@dataclass(frozen=True)
class CachedAction:
    """One serialized action, exact for request times in ``[lo_ts, hi_ts)``."""

    body: bytes
    etag: str
    source: str
    lo_ts: int
    hi_ts: int

    def covers(self, now_ts: int) -> bool:
        return self.lo_ts <= now_ts < self.hi_ts


@dataclass
class _Entry:
    value: CachedAction
    expires: float  # monotonic seconds
    refresh_at: float  # a hit from then on reloads it in the background
    changes: int  # its building's change notices when it was read


class ActionCache:
    """A bounded LRU of :class:`CachedAction` with a TTL (see the module docstring).

    Thread-safe: the event loop reads and fills it, writers in worker threads (and the
    cycle's thread) invalidate it. ``ttl_s = 0`` disables it (every request loads).
    """

    def __init__(
        self,
        *,
        ttl_s: float,
        max_entries: int,
        monotonic: Callable[[], float] = time.monotonic,
        reload: Reload | None = None,
        max_reloads: int = 16,
    ) -> None:
        if ttl_s < 0 or max_entries < 1:
            raise ValueError(f"ttl_s ≥ 0 and max_entries ≥ 1, got {ttl_s}, {max_entries}")
        self.ttl_s, self.max_entries, self._now = float(ttl_s), int(max_entries), monotonic
        self.reload, self.max_reloads = reload, max_reloads
        self._lock = threading.Lock()
        self._entries: OrderedDict[Key, _Entry] = OrderedDict()
        self._keys: dict[str, set[Key]] = {}  # building id → its keys in _entries
        self._flights: SingleFlight[Key, CachedAction] = SingleFlight()
        self.refreshes: BackgroundRefresh[Key] = BackgroundRefresh("action")
        self._generation = 0
        # Change notices per building: a reload stores its answer only if none came for
        # its building since it started (the later notice's own reload owns the entry).
        self._changes: dict[str, int] = {}
        self._single: tuple[tuple[str | None, int], float] | None = None
        self.hits = self.misses = 0
        self._listener: _WeakListener | None = None

    def __len__(self) -> int:
        return len(self._entries)

    # --- reads -------------------------------------------------------------------
    def get(self, building_id: str, carry_over_h: int, now_ts: int) -> CachedAction | None:
        """The cached answer at ``now_ts``, or None (absent, expired, outside its span)."""
        key = (building_id, hour_floor(now_ts), carry_over_h)
        now = self._now()
        with self._lock:
            entry = self._entries.get(key)
            if entry is None or entry.expires <= now or not entry.value.covers(now_ts):
                return None
            self._entries.move_to_end(key)
            self.hits += 1
            changes = self._changes.get(building_id, 0)
        if entry.refresh_at <= now and self.reload is not None:
            self.refreshes.start(key, lambda: self._reload_one(key, entry, changes, True))
        return entry.value

    async def get_or_load(
        self,
        building_id: str,
        carry_over_h: int,
        now_ts: int,
        load: Callable[[], CachedAction],
    ) -> CachedAction:
        """The cached answer at ``now_ts``, else ``load()`` run in the threadpool (once
        for all concurrent misses of the key) and stored. ``load``'s exceptions reach
        every request that waited for it."""
        for _ in range(2):  # a shared load whose span misses now_ts: load again, once
            hit = self.get(building_id, carry_over_h, now_ts)
            if hit is not None:
                return hit
            key = (building_id, hour_floor(now_ts), carry_over_h)
            generation = self.generation()
            self.misses += 1

            def store(value: CachedAction, key: Key = key, generation: int = generation) -> None:
                self.put(key, value, generation)

            value = await self._flights.run(key, load, store)
            if value.covers(now_ts):
                return value
        self.misses += 1
        return await run_in_threadpool(load)

    # --- writes ------------------------------------------------------------------
    def generation(self) -> int:
        """Take before reading the database for :meth:`put`."""
        with self._lock:
            return self._generation

    def put(self, key: Key, value: CachedAction, generation: int) -> bool:
        """Store ``value`` unless a change was noticed since ``generation`` was taken."""
        if self.ttl_s <= 0:
            return False
        with self._lock:
            if generation != self._generation:
                return False
            self._store(key, value, self._changes.get(key[0], 0))
            return True

    def _store(self, key: Key, value: CachedAction, changes: int) -> None:  # holding the lock
        now = self._now()
        refresh_at = now + REFRESH_FRACTION * self.ttl_s
        self._entries[key] = _Entry(value, now + self.ttl_s, refresh_at, changes)
        self._entries.move_to_end(key)
        self._keys.setdefault(key[0], set()).add(key)
        while len(self._entries) > self.max_entries:
            self._unlink(self._entries.popitem(last=False)[0])

    def _unlink(self, key: Key) -> None:  # holding the lock; key already out of _entries
        keys = self._keys.get(key[0])
        if keys is not None:
            keys.discard(key)
            if not keys:
                del self._keys[key[0]]

    def _drop(self, key: Key) -> None:  # holding the lock
        if self._entries.pop(key, None) is not None:
            self._unlink(key)

    def invalidate(self, building_ids: Iterable[str]) -> None:
        """A change to these buildings was committed: no answer read before it is served
        once this returns.

        With a ``reload``, each building's newest entry (up to ``max_reloads``) is read
        again here, in the writer's thread, and replaces the old one (served until then:
        the writer has not returned yet), so that polling gateways do not all wait for
        one load; other entries are dropped, as are loads in flight."""
        ids = set(building_ids)
        with self._lock:
            self._generation += 1
            self._single = None  # a building created or removed changes the short paths
            kept: dict[Key, tuple[_Entry, int]] = {}
            for b in ids:
                self._changes[b] = self._changes.get(b, 0) + 1
                keys = sorted(self._keys.get(b, ()), key=lambda k: k[1])
                if self.reload is not None and keys and len(kept) < self.max_reloads:
                    kept[keys[-1]] = (self._entries[keys[-1]], self._changes[b])
                    keys.pop()
                for key in keys:
                    self._drop(key)
        self._flights.drop(keep=lambda k: k[0] not in ids)  # later misses load afresh
        for key, (old, changes) in kept.items():
            self._reload_one(key, old, changes)

    def _reload_one(self, key: Key, old: _Entry, changes: int, ahead: bool = False) -> None:
        """Replace the entry of ``key`` by a fresh read made after ``changes`` notices for
        its building: a notice's reload replaces any entry read before its notice (even
        when a later notice's reload is under way: that one replaces this one in turn); a
        reload ``ahead`` of expiry replaces only ``old``, and only if no notice came since.
        A failed reload drops the entry (after a notice: the next request loads) or, ahead
        of expiry, leaves it to expire. An entry dropped meanwhile stays dropped."""
        value = None
        try:
            if self.reload is not None:
                value = self.reload(key[0], key[2])
        except Exception:
            log.exception("reloading the action of %s failed", key[0])
            if ahead:
                return
        with self._lock:
            current = self._entries.get(key)
            if current is None:
                return
            if ahead:
                if current is not old or self._changes.get(key[0], 0) != changes:
                    return
            elif current.changes >= changes:
                return  # read after this notice already
            self._drop(key)
            if value is not None:
                self._store((key[0], hour_floor(value.lo_ts), key[2]), value, changes)

    def clear(self) -> None:
        with self._lock:
            self._generation += 1
            self._single = None
            self._entries.clear()
            self._keys.clear()
        self._flights.drop()

    # --- the short paths' only building --------------------------------------------
    def peek_single(self) -> tuple[str | None, int] | None:
        """The cached :meth:`single_building` answer, None when it must be loaded."""
        with self._lock:
            memo = self._single
        return memo[0] if memo is not None and memo[1] > self._now() else None

    async def single_building(
        self, load: Callable[[], tuple[str | None, int]]
    ) -> tuple[str | None, int]:
        """(the only building's id or None, the number of buildings), cached like an
        action: for ``ttl_s`` or until a change notice."""
        with self._lock:
            generation, memo = self._generation, self._single
        if memo is not None and memo[1] > self._now():
            return memo[0]
        value = await run_in_threadpool(load)
        with self._lock:
            if self.ttl_s > 0 and generation == self._generation:
                self._single = (value, self._now() + self.ttl_s)
        return value

    def listen(self) -> None:
        """Invalidate on :func:`service.plan_events.notify_plans_changed` until
        :meth:`close` (the listener holds the cache weakly, so a dropped app is
        collected even if it never closed it)."""
        if self._listener is None:
            self._listener = _WeakListener(self)
            plan_events.add_listener(self._listener)

    def close(self) -> None:
        """Stop listening and forget everything (the app shut down: its engine is gone,
        so a later notice must not read through it); :meth:`listen` starts again."""
        if self._listener is not None:
            plan_events.remove_listener(self._listener)
            self._listener = None
        self.reload = None
        self.clear()


class _WeakListener:
    def __init__(self, cache: ActionCache) -> None:
        self._ref = weakref.ref(cache)

    def __call__(self, building_ids: frozenset[str]) -> None:
        cache = self._ref()
        if cache is None:
            plan_events.remove_listener(self)
        else:
            cache.invalidate(building_ids)
