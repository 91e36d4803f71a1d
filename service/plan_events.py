"""In-process notice that what ``/action`` returns for some buildings may have changed.

Writers (the cycle after committing plans; API routes after committing holds, away periods,
prices, building settings, discomfort prices, parameter versions) call
:func:`notify_plans_changed` *after* their commit; readers that cache derived answers (the
API's action cache) register a listener and drop those buildings' entries. Only this
process hears it: another replica's write is seen when its cache entries expire.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable

log = logging.getLogger("bldgctl.plan_events")

Listener = Callable[[frozenset[str]], None]

_lock = threading.Lock()
_listeners: list[Listener] = []


def add_listener(fn: Listener) -> None:
    """Call ``fn(building_ids)`` on every :func:`notify_plans_changed` (idempotent)."""
    with _lock:
        if fn not in _listeners:
            _listeners.append(fn)


def remove_listener(fn: Listener) -> None:
    """Stop calling ``fn``; a listener that was never added is ignored."""
    with _lock:
        if fn in _listeners:
            _listeners.remove(fn)


def notify_plans_changed(building_ids: Iterable[str]) -> None:
    """Tell every listener that these buildings' actions may have changed.

    Call after the change is committed, so a listener that reloads sees it. Thread-safe;
    a listener's exception is logged and never reaches the writer (its write has
    succeeded; a stale cache entry still expires after its TTL).
    """
    ids = frozenset(building_ids)
    if not ids:
        return
    with _lock:
        listeners = tuple(_listeners)  # called outside the lock: a listener may add/remove
    for fn in listeners:
        try:
            fn(ids)
        except Exception:
            log.exception("plan-change listener %r failed for %d building(s)", fn, len(ids))
