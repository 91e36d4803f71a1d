"""How the daemon's process runs the API: uvicorn's event loop and HTTP parser, the
interpreter's thread switch interval, and the garbage collector after start-up.

The event loop (uvloop) gives up the interpreter lock (GIL) between its callbacks, and
takes it back for the next one; while another thread of the process computes — the
hourly cycle, in ``serve``'s scheduler thread — each take waits until that thread hands
the lock over, which Python forces only after the switch interval (default 0.005 s). A
request needs several callbacks, and they queue, so a shorter switch interval shortens
``/action``'s tail latency while a cycle computes (:func:`set_switch_interval`;
``bench/api_load.py``, figures in docs/scaling.md).

With torch, SQLAlchemy and the app loaded the heap holds about a million objects, and
each full (generation-2) collection walks all of them: pauses, a few per second under
load, that set the p99 latency of ``/action`` (docs/scaling.md, "Figures behind the
code"). Objects alive once start-up is done live as long as the process, so
:func:`freeze_after_startup` moves them out of the collector's reach (``gc.freeze``);
later collections walk only what was allocated since.
"""

from __future__ import annotations

import gc
import importlib.util
import logging
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

log = logging.getLogger("bldgctl.runtime")


def uvicorn_options() -> dict[str, Any]:
    """uvloop and httptools when installed (``uvicorn[standard]``), else the pure-Python
    asyncio loop and h11; named explicitly so that the choice is logged and testable."""
    fast_loop = importlib.util.find_spec("uvloop") is not None
    fast_http = importlib.util.find_spec("httptools") is not None
    return {
        "loop": "uvloop" if fast_loop else "asyncio",
        "http": "httptools" if fast_http else "h11",
    }


def set_switch_interval(seconds: float) -> float:
    """Set the process's thread switch interval (``sys.setswitchinterval``); returns the
    previous one. For a server process: it applies to every thread."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    return before


@asynccontextmanager
async def freeze_after_startup(app: FastAPI) -> AsyncIterator[None]:
    """A lifespan hook, last in the list: collect once, then freeze what is left.

    For a long-running server process only: frozen objects are never collected, so a
    process that creates and drops many apps (a test run) must not use it.
    """
    gc.collect()
    gc.freeze()
    log.debug("froze %d start-up objects out of the garbage collector", gc.get_freeze_count())
    try:
        yield
    finally:
        gc.unfreeze()
