"""The cycle runs below the API's CPU priority: its own thread only (Linux)."""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable
from typing import Any

import pytest

from service.cycle.scheduling.priority import lower_this_thread

linux_only = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="niceness is per thread only on Linux"
)


def _in_thread(work: Callable[[], Any]) -> Any:
    out: list[Any] = []
    thread = threading.Thread(target=lambda: out.append(work()))
    thread.start()
    thread.join()
    return out[0]


def _mine() -> int:
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


@linux_only
def test_only_the_calling_thread_is_lowered_and_only_once() -> None:
    before = _mine()

    def work() -> tuple[int, int, int]:
        first = lower_this_thread(5)
        again = lower_this_thread(5)  # a second hour in the same thread: unchanged
        return first, again, _mine()

    first, again, niceness = _in_thread(work)
    assert first == again == niceness == min(19, before + 5)
    assert _mine() == before  # this thread, and so the process's others, untouched


def test_zero_does_nothing_and_the_range_is_checked() -> None:
    before = _mine()
    assert _in_thread(lambda: (lower_this_thread(0), _mine())) == (0, before)
    for bad in (-1, 20):
        with pytest.raises(ValueError, match=r"nice: must be in 0\.\.19"):
            lower_this_thread(bad)
