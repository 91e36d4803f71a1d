"""In-process cache of API-key authentication, so a request needs no database read.

Positive entries map a key's public id to (stored SHA-256 of the key, principal) for
``ttl_s`` seconds; a request's key is checked against that hash in constant time, as
against the database. A key's hash never changes (ids are never reused), so a request
naming a cached id with a wrong secret is refused without reading the database. Failed
lookups are remembered only by the SHA-256 of the token (never the token), in a
separate, smaller LRU, so a flood of made-up keys cannot grow memory beyond it.

A key created or revoked by this process takes effect at once (the repository's
post-commit notice, :func:`service.repo.keys.add_key_listener`); one revoked by another
process (``bldgctl keys revoke``, a replica) within ``ttl_s``. With ``revalidate`` set,
a key used late in its entry's life is checked again in the background
(:mod:`service.api.refresh_ahead`), so that a busy gateway's key never expires under load.
"""

from __future__ import annotations

import hmac
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from service.api.principal import Principal
from service.api.refresh_ahead import REFRESH_FRACTION, BackgroundRefresh
from service.api.single_flight import SingleFlight
from service.repo.keys import add_key_listener, key_hash, remove_key_listener, split_token


@dataclass(frozen=True)
class _Known:
    key_hash: str
    principal: Principal
    expires: float
    refresh_at: float


class Unknown:
    """:meth:`PrincipalCache.lookup` found nothing: ask the database."""


UNKNOWN = Unknown()
# ASGI scope key: (token, lookup result) of a check already made for this request.
CHECKED_KEY = "bldgctl.key_checked"
Verified = tuple["Principal | None", str | None]  # the database's answer, its stored hash


class PrincipalCache:
    """Authentication results by key id (valid) and by token hash (refused); thread-safe.

    ``ttl_s = 0`` disables caching (every request reads the database). ``revalidate``
    (set by the app while it runs): the database's (principal, stored hash) of a token,
    for background re-checks.
    """

    revalidate: Callable[[str], Verified] | None = None

    def __init__(
        self,
        *,
        ttl_s: float,
        max_keys: int = 10_000,
        max_refused: int = 1_000,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if ttl_s < 0 or max_keys < 1 or max_refused < 0:
            raise ValueError(f"ttl_s ≥ 0, max_keys ≥ 1, max_refused ≥ 0; got {ttl_s}")
        self.ttl_s, self.max_keys, self.max_refused = float(ttl_s), max_keys, max_refused
        self._now = monotonic
        self._lock = threading.Lock()
        self._known: OrderedDict[str, _Known] = OrderedDict()
        self._refused: OrderedDict[str, float] = OrderedDict()  # token hash → expiry
        self._generation = 0
        self._flights: SingleFlight[str, Verified] = SingleFlight()
        self._listener: _WeakListener | None = None
        self.refreshes: BackgroundRefresh[str] = BackgroundRefresh("API key")

    def sizes(self) -> tuple[int, int]:
        """(cached valid keys, cached refused token hashes)."""
        return len(self._known), len(self._refused)

    def lookup(
        self, token: str, scope: Mapping[str, Any] | None = None
    ) -> Principal | Unknown | None:
        """The principal of ``token``, None when it is known to be refused, else UNKNOWN.

        ``scope``: the request's ASGI scope; a check made earlier in the same request
        (:data:`CHECKED_KEY`) is reused rather than made again."""
        if scope is not None:
            checked = scope.get(CHECKED_KEY)
            if checked is not None and checked[0] == token:
                return checked[1]
        parts = split_token(token)
        if parts is None:
            return None  # malformed: refused without a lookup, as by verify_key
        digest = key_hash(token)
        now = self._now()
        with self._lock:
            known = self._known.get(parts[0])
            if known is not None and known.expires > now:
                self._known.move_to_end(parts[0])
                if not hmac.compare_digest(known.key_hash, digest):
                    return None
                generation = self._generation
                if known.refresh_at <= now and self.revalidate is not None:
                    self.refreshes.start(parts[0], lambda: self._recheck(token, generation))
                return known.principal
            refused = self._refused.get(digest)
            if refused is not None and refused > now:
                return None
        return UNKNOWN

    def generation(self) -> int:
        """Take before reading the database for :meth:`store`."""
        with self._lock:
            return self._generation

    def store(
        self, token: str, principal: Principal | None, stored_hash: str | None, generation: int
    ) -> None:
        """Remember the database's answer for ``token`` (``stored_hash``: the key row's
        hash, for a valid key) unless a key changed since ``generation`` was taken."""
        if self.ttl_s <= 0:
            return
        parts = split_token(token)
        with self._lock:
            if generation != self._generation or parts is None:
                return
            now = self._now()
            expires = now + self.ttl_s
            if principal is not None and stored_hash is not None:
                refresh_at = now + REFRESH_FRACTION * self.ttl_s
                self._known[parts[0]] = _Known(stored_hash, principal, expires, refresh_at)
                self._known.move_to_end(parts[0])
                while len(self._known) > self.max_keys:
                    self._known.popitem(last=False)
                return
            digest = key_hash(token)
            known = self._known.get(parts[0])
            if known is not None and hmac.compare_digest(known.key_hash, digest):
                del self._known[parts[0]]  # this very key is refused now: revoked
            if self.max_refused > 0:
                self._refused[digest] = expires
                self._refused.move_to_end(digest)
                while len(self._refused) > self.max_refused:
                    self._refused.popitem(last=False)

    def _recheck(self, token: str, generation: int) -> None:
        """The background re-check of a cached key (in the threadpool)."""
        check = self.revalidate
        if check is not None:
            principal, stored_hash = check(token)
            self.store(token, principal, stored_hash, generation)

    async def verify(self, token: str, load: Callable[[], Verified]) -> Principal | None:
        """``load()`` (the database's (principal, stored hash)) in the threadpool, once
        for all concurrent requests with this token, and :meth:`store` its answer."""
        generation = self.generation()

        def store(value: Verified) -> None:
            self.store(token, value[0], value[1], generation)

        principal, _ = await self._flights.run(key_hash(token), load, store)
        return principal

    def keys_changed(self, key_ids: frozenset[str]) -> None:
        """Forget these keys (revoked) and every refusal (a created key may be among them)."""
        with self._lock:
            self._generation += 1
            for key_id in key_ids:
                self._known.pop(key_id, None)
            self._refused.clear()
        self._flights.drop()

    def listen(self) -> None:
        """Hear this process's key commits until :meth:`close` (held weakly)."""
        if self._listener is None:
            self._listener = _WeakListener(self)
            add_key_listener(self._listener)

    def close(self) -> None:
        """Stop listening and forget every answer (the app shut down); :meth:`listen`
        starts again."""
        if self._listener is not None:
            remove_key_listener(self._listener)
            self._listener = None
        self.revalidate = None  # its engine is disposed next
        with self._lock:
            self._generation += 1
            self._known.clear()
            self._refused.clear()


class _WeakListener:
    def __init__(self, cache: PrincipalCache) -> None:
        self._ref = weakref.ref(cache)

    def __call__(self, key_ids: frozenset[str]) -> None:
        cache = self._ref()
        if cache is None:
            remove_key_listener(self)
        else:
            cache.keys_changed(key_ids)
