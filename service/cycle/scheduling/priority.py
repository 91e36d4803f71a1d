"""The cycle's CPU priority below the API's, where both share a machine.

An hour's cycle has the rest of the hour; a gateway's poll has milliseconds. On 2 cores
with the API, its load and a cycle all wanting CPU, a cycle thread at the API's priority
took a core from the event loop for long stretches (SQLite and torch run without the
GIL, so the two threads compete for cores, not only for the GIL), which alone raised
``/action``'s p99 latency in `bench/api_load.py` (docs/scaling.md, "Figures behind the
code"). Lowering the
priority of just the thread that runs cycles — on Linux niceness is per thread — lets
the loop preempt it.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

log = logging.getLogger("bldgctl.priority")
_lowered = threading.local()


def lower_this_thread(nice: int) -> int:
    """Add ``nice`` (0–19) to the calling thread's niceness, once per thread.

    Only on Linux, where niceness is a property of each thread (``setpriority`` on the
    thread id); elsewhere it would lower the whole process, API included, so it does
    nothing. A thread's niceness cannot be raised back without privileges: call it only
    from a thread that runs nothing but cycles (the scheduler's). Returns the thread's
    niceness afterwards (0 where nothing was done).
    """
    if not 0 <= nice <= 19:
        raise ValueError(f"nice: must be in 0..19, got {nice}")
    if nice == 0 or not sys.platform.startswith("linux"):
        return 0
    done = getattr(_lowered, "nice", None)
    if done is not None:
        return int(done)
    tid = threading.get_native_id()
    target = min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice)
    os.setpriority(os.PRIO_PROCESS, tid, target)
    _lowered.nice = target
    log.debug("cycle thread %d runs at niceness %d", tid, target)
    return target
